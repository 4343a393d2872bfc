//! A mock ChiTu board behind a pseudo-terminal: answers the M-codes with the replies real boards
//! give (as mariner's tests record them), and prints the `.goo` it finds in its storage directory
//! on its own clock, reporting bytes in `M4000`.
//!
//! Like a real board it caches its USB drive's directory: a file copied in is seen only after a
//! re-attach ([`ChituMock::reattach`]; `lampshade mock-printer --dialect chitu` does it on SIGUSR1,
//! so a test's `storage_reattach` is `kill -USR1 <pid>`). One thread owns the pty and the clock.

use crate::printer::journal::{self, JournalEntry};
use crate::printer::lampshade::mock::{Faults, MockError};
use crate::printer::pty::{MockThread, Pty};
use crate::slice::format::JobReader;
use nix::poll::{PollFd, PollFlags, PollTimeout};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::Write;
use std::ops::Range;
use std::os::fd::AsFd;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Known firmware behaviour to reproduce.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Quirk {
    /// `D:a/b` counts bytes read.
    #[default]
    None,
    /// `D:a/b` counts bytes remaining.
    BytesRemaining,
    /// `M4000` answers a bare `ok N:0` (no status), as the broken M400x replies of some firmware.
    BrokenM4000,
    /// The board goes idle (`D:0/0`) the instant its last layer ends, with no end phase showing
    /// the whole file read (`D:size/size`) first: a host that polls can miss the last layers.
    IdleAtEnd,
}

/// A firmware quirk the mock does not know.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("unknown firmware quirk `{0}` (known: bytes-remaining, broken-m4000, idle-at-end)")]
pub struct UnknownQuirk(pub String);

impl std::str::FromStr for Quirk {
    type Err = UnknownQuirk;
    /// `bytes-remaining` / `broken-m4000` / `idle-at-end` (`none` for none).
    fn from_str(s: &str) -> Result<Quirk, UnknownQuirk> {
        match s {
            "none" | "" => Ok(Quirk::None),
            "bytes-remaining" => Ok(Quirk::BytesRemaining),
            "broken-m4000" => Ok(Quirk::BrokenM4000),
            "idle-at-end" => Ok(Quirk::IdleAtEnd),
            _ => Err(UnknownQuirk(s.to_string())),
        }
    }
}

/// How to run a mock ChiTu board.
#[derive(Clone, Debug)]
pub struct ChituMockOptions {
    /// Where to put the symlink to the pty slave.
    pub link: PathBuf,
    /// The directory the board sees as its USB drive.
    pub storage: PathBuf,
    /// Multiplies every layer time (from the layer definitions) and the homing time.
    pub time_scale: f64,
    /// One JSON line per exposed layer is appended here.
    pub journal: Option<PathBuf>,
    /// Every line received is appended here.
    pub command_log: Option<PathBuf>,
    /// Firmware behaviour.
    pub quirk: Quirk,
    /// `disconnect_at`, `reboot_at` and `error_at` are honoured (after that layer index finished).
    pub faults: Faults,
}

impl ChituMockOptions {
    /// Defaults: time scale 0.001, no journal, no quirk, no faults.
    pub fn new(link: impl Into<PathBuf>, storage: impl Into<PathBuf>) -> Self {
        ChituMockOptions {
            link: link.into(),
            storage: storage.into(),
            time_scale: 0.001,
            journal: None,
            command_log: None,
            quirk: Quirk::None,
            faults: Faults::default(),
        }
    }
}

/// The firmware version the mock reports (a real board's, from mariner's tests).
pub(crate) const FIRMWARE: &str = "V4.3.4_LCDC";
/// Printer seconds a board homes before the first layer (it reports `D:0/size` meanwhile).
pub const HOMING_S: f64 = 2.0;
/// Printer seconds a board ends a print after its last layer (it reports the whole file read
/// meanwhile), unless [`Quirk::IdleAtEnd`]; then it is idle, the file still selected.
pub const ENDING_S: f64 = 2.0;
/// What the board says when the `error-at` fault pauses it.
pub const ERROR_WORDS: &str = "Error:Resin level low, print paused";

/// A running mock ChiTu board; stops when dropped.
pub struct ChituMock {
    reattach: Arc<AtomicBool>,
    journal: Arc<Mutex<Vec<JournalEntry>>>,
    commands: Arc<Mutex<Vec<String>>>,
    thread: MockThread,
}

impl ChituMock {
    /// Make the pty, place the symlink, read the storage directory and start the board thread.
    pub fn spawn(o: ChituMockOptions) -> Result<ChituMock, MockError> {
        let pty = Pty::open(&o.link)?;
        let open = |p: &Option<PathBuf>| -> Result<Option<File>, MockError> {
            p.as_ref()
                .map(|p| {
                    std::fs::OpenOptions::new()
                        .create(true)
                        .append(true)
                        .open(p)
                        .map_err(|e| MockError::Journal { path: p.clone(), detail: e.to_string() })
                })
                .transpose()
        };
        let (journal_file, log_file) = (open(&o.journal)?, open(&o.command_log)?);
        let reattach = Arc::new(AtomicBool::new(false));
        let journal = Arc::new(Mutex::new(Vec::new()));
        let commands = Arc::new(Mutex::new(Vec::new()));
        let mut b = Board {
            listing: list(&o.storage),
            o: o.clone(),
            pty,
            line: Vec::new(),
            selected: None,
            print: None,
            fired: (false, false, false),
            journal_file,
            log_file,
            journal: journal.clone(),
            commands: commands.clone(),
            z: 0.0,
        };
        let reattach_t = reattach.clone();
        let thread = MockThread::spawn("mock-chitu", &o.link, move |stop| b.run(stop, &reattach_t))
            .map_err(|e| MockError::Thread(e.to_string()))?;
        Ok(ChituMock { reattach, journal, commands, thread })
    }

    /// Re-attach the USB drive: the board reads its directory again.
    pub fn reattach(&self) {
        self.reattach.store(true, Ordering::Relaxed);
    }

    /// A handle that re-attaches the drive from another thread (a host's re-attach command).
    pub fn reattach_handle(&self) -> impl Fn() + Send + 'static {
        let r = self.reattach.clone();
        move || r.store(true, Ordering::Relaxed)
    }

    /// The layers exposed so far.
    pub fn journal(&self) -> Vec<JournalEntry> {
        self.journal.lock().map(|j| j.clone()).unwrap_or_default()
    }

    /// Every line received so far.
    pub fn commands(&self) -> Vec<String> {
        self.commands.lock().map(|c| c.clone()).unwrap_or_default()
    }

    /// True while the board thread runs.
    pub fn is_running(&self) -> bool {
        self.thread.is_running()
    }

    /// Stop the board and remove its symlink.
    pub fn stop(&mut self) {
        self.thread.stop();
    }
}

/// The files the drive holds (name → size), as the board caches them.
fn list(dir: &Path) -> BTreeMap<String, u64> {
    std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let m = e.metadata().ok().filter(|m| m.is_file())?;
            Some((e.file_name().to_string_lossy().into_owned(), m.len()))
        })
        .collect()
}

struct Print {
    name: String,
    reader: Box<dyn JobReader>,
    spans: Vec<Range<u64>>,
    size: u64,
    /// `None` while homing.
    layer: Option<u32>,
    /// Every layer exposed: the board ends the print.
    ending: bool,
    phase_end: Instant,
    paused: Option<Duration>,
}

struct Board {
    o: ChituMockOptions,
    pty: Pty,
    line: Vec<u8>,
    listing: BTreeMap<String, u64>,
    selected: Option<String>,
    print: Option<Print>,
    /// disconnect, reboot, error fired.
    fired: (bool, bool, bool),
    journal_file: Option<File>,
    log_file: Option<File>,
    journal: Arc<Mutex<Vec<JournalEntry>>>,
    commands: Arc<Mutex<Vec<String>>>,
    z: f32,
}

impl Board {
    fn run(&mut self, stop: &AtomicBool, reattach: &AtomicBool) {
        let mut buf = [0u8; 1024];
        while !stop.load(Ordering::Relaxed) {
            if reattach.swap(false, Ordering::Relaxed) {
                self.listing = list(&self.o.storage);
            }
            self.tick();
            let ready = {
                let mut fds = [PollFd::new(self.pty.master.as_fd(), PollFlags::POLLIN)];
                nix::poll::poll(&mut fds, PollTimeout::from(5u16)).unwrap_or(0) > 0
                    && fds[0].revents().is_some_and(|r| r.contains(PollFlags::POLLIN))
            };
            if !ready {
                continue;
            }
            let n = match nix::unistd::read(&self.pty.master, &mut buf) {
                Ok(n) => n,
                Err(_) => {
                    std::thread::sleep(Duration::from_millis(5));
                    continue;
                }
            };
            for &c in &buf[..n] {
                if c == b'\n' || c == b'\r' {
                    if !self.line.is_empty() {
                        let l = String::from_utf8_lossy(&std::mem::take(&mut self.line)).trim().to_string();
                        self.command(&l);
                    }
                } else if self.line.len() < 1024 {
                    self.line.push(c);
                }
            }
        }
    }

    fn say(&self, text: &str) {
        self.pty.write(text.as_bytes());
    }

    fn log(&mut self, line: &str) {
        if let Some(f) = &mut self.log_file {
            let _ = writeln!(f, "{line}");
        }
        if let Ok(mut c) = self.commands.lock() {
            c.push(line.to_string());
        }
    }

    fn layer_seconds(&mut self, index: u32) -> f64 {
        let p = self.print.as_mut().expect("printing");
        p.reader.layer_settings(index).map_or(0.0, |l| l.seconds())
    }

    fn scaled(&self, printer_s: f64) -> Duration {
        Duration::from_secs_f64((printer_s * self.o.time_scale).max(0.0))
    }

    fn command(&mut self, line: &str) {
        self.log(line);
        let word = line.split_whitespace().next().unwrap_or("").to_ascii_uppercase();
        let arg = line[line.find(char::is_whitespace).unwrap_or(line.len())..].trim();
        const OK: &str = "ok N:0\r\n";
        const NOT_PRINTING: &str = "Error:It's not printing now!\r\nok N:0\r\n";
        match word.as_str() {
            "M4002" => self.say(&format!("ok {FIRMWARE}\r\n")),
            "M4000" => self.status(),
            "M114" => {
                // The state as of now, not as of the last loop turn.
                self.tick();
                self.say(&format!("ok X:0.000000 Y:0.000000 Z:{:.6} E:0.000000\r\n", self.z))
            }
            "M4006" => self.say(&format!("ok '{}'\r\n", self.selected.as_deref().unwrap_or(""))),
            "M23" => {
                let name = arg.trim_start_matches('/');
                match self.listing.get(name) {
                    Some(size) => {
                        self.say(&format!("File opened:/{name} Size:{size}\r\nFile selected\r\n{OK}"));
                        self.selected = Some(name.to_string());
                    }
                    None => self.say(&format!(
                        "//############Error!cann't open file {name}!\r\nopen failed, File :{name}\r\n{OK}"
                    )),
                }
            }
            "M6030" => {
                let name = arg.trim_matches('\'').trim_start_matches('/').to_string();
                // Opening the file and homing make this reply slow on real boards.
                std::thread::sleep(Duration::from_millis(200));
                if self.print.is_some() {
                    return self.say(&format!("Error:printing now!\r\n{OK}"));
                }
                if self.selected.as_deref() != Some(name.as_str()) || !self.listing.contains_key(&name) {
                    return self.say(&format!("//############Error!cann't open file {name}!\r\n{OK}"));
                }
                // The firmware opens only its own formats (mariner refuses others too): a `.goo`
                // on the drive is a print that never starts.
                let opened = crate::slice::format::open(&self.o.storage.join(&name));
                if opened.as_ref().is_ok_and(|r| !super::READS.contains(&r.header().format.format)) {
                    return self.say(&format!("//############Error!cann't open file {name}!\r\n{OK}"));
                }
                match opened {
                    Ok(reader) => {
                        let spans = reader.layer_spans();
                        let size = self.listing[&name];
                        let phase_end = Instant::now() + self.scaled(HOMING_S);
                        self.print = Some(Print {
                            name,
                            reader,
                            spans,
                            size,
                            layer: None,
                            ending: false,
                            phase_end,
                            paused: None,
                        });
                        self.say(OK);
                    }
                    Err(e) => self.say(&format!("Error:{e}\r\n{OK}")),
                }
            }
            "M25" => match &mut self.print {
                Some(p) if p.paused.is_none() => {
                    p.paused = Some(p.phase_end.saturating_duration_since(Instant::now()));
                    self.say(OK)
                }
                _ => self.say(NOT_PRINTING),
            },
            "M24" => {
                if let Some(p) = &mut self.print {
                    if let Some(left) = p.paused.take() {
                        p.phase_end = Instant::now() + left;
                    }
                }
                self.say(OK)
            }
            "M33" => {
                if self.print.take().is_some() {
                    self.say(OK)
                } else {
                    self.say(NOT_PRINTING)
                }
            }
            "M6040" => self.reboot(),
            _ => self.say(OK),
        }
    }

    fn status(&mut self) {
        if self.o.quirk == Quirk::BrokenM4000 {
            return self.say("ok N:0\r\n");
        }
        // The state as of now: a layer shorter than a loop turn is not seen as still running.
        self.tick();
        let (a, b, paused) = match &self.print {
            None => (0, 0, 0),
            Some(p) => {
                let read = if p.ending { p.size } else { p.layer.map_or(0, |l| p.spans[l as usize].end) };
                let a = if self.o.quirk == Quirk::BytesRemaining { p.size - read } else { read };
                (a, p.size, u8::from(p.paused.is_some()))
            }
        };
        let f = if self.print.is_some() { "256/256" } else { "0/0" };
        self.say(&format!("ok B:0/0 X:0.000 Y:0.000 Z:{:.3} F:{f} D:{a}/{b}/{paused} \r\n", self.z));
    }

    fn reboot(&mut self) {
        // A reboot forgets the print and the selection, and reads the drive afresh.
        self.print = None;
        self.selected = None;
        self.listing = list(&self.o.storage);
        self.z = 0.0;
    }

    /// Run every phase that has ended by now (layers shorter than a loop turn included).
    fn tick(&mut self) {
        while self.step() {}
    }

    /// End the phase running if its time is up; true when one ended.
    fn step(&mut self) -> bool {
        let now = Instant::now();
        let Some(p) = &self.print else { return false };
        if p.paused.is_some() || now < p.phase_end {
            return false;
        }
        if p.ending {
            self.print = None;
            return false;
        }
        let (finished, layers) = (p.layer, p.spans.len() as u32);
        if let Some(index) = finished {
            self.expose(index);
        }
        let next = finished.map_or(0, |i| i + 1);
        if self.print.is_none() {
            return false;
        }
        if next >= layers {
            if self.o.quirk == Quirk::IdleAtEnd {
                self.print = None;
                return false;
            }
            let end = Instant::now() + self.scaled(ENDING_S);
            if let Some(p) = &mut self.print {
                p.ending = true;
                p.phase_end = end;
            }
            return true;
        }
        let d = self.layer_seconds(next);
        let end = Instant::now() + self.scaled(d);
        if let Some(p) = &mut self.print {
            p.layer = Some(next);
            p.phase_end = end;
        }
        if let Some(index) = finished {
            self.faults_after(index);
        }
        true
    }

    /// Layer `index` is exposed and lifted: journal it.
    fn expose(&mut self, index: u32) {
        let Some(p) = &mut self.print else { return };
        let Ok(layer) = p.reader.layer(index) else { return };
        self.z = layer.z_mm;
        let e = JournalEntry::of_layer(&p.name, &layer);
        journal::record(e, self.journal_file.as_mut(), &self.journal);
    }

    fn faults_after(&mut self, index: u32) {
        let f = self.o.faults.clone();
        if f.disconnect_at == Some(index) && !self.fired.0 {
            self.fired.0 = true;
            // The old pair closes here: the host sees a hang-up and must reopen the link.
            if let Ok(p) = Pty::open(&self.o.link) {
                self.pty = p;
            }
        }
        if f.reboot_at == Some(index) && !self.fired.1 {
            self.fired.1 = true;
            self.reboot();
        }
        if f.error_at == Some(index) && !self.fired.2 {
            self.fired.2 = true;
            if let Some(p) = &mut self.print {
                p.paused = Some(p.phase_end.saturating_duration_since(Instant::now()));
                self.say(&format!("{ERROR_WORDS}\r\n"));
            }
        }
    }
}
