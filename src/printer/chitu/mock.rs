//! A mock ChiTu board behind a pseudo-terminal: answers the M-codes with the replies real boards
//! give (as mariner's tests record them), and prints the job file it finds in its storage directory
//! on its own clock, reporting bytes in `M4000`.
//!
//! Like a real board it caches its USB drive's directory: a file copied in is seen only after a
//! re-attach ([`ChituMock::reattach`]; `lampshade mock-printer --dialect chitu` does it on SIGUSR1,
//! so a test's `storage_reattach` is `kill -USR1 <pid>`). One thread owns the pty and the clock.

use crate::printer::chitu_board_mock::{append_to, BoardFaults, BoardSim, StartRefused, Struck};
pub use crate::printer::chitu_board_mock::{Quirk, UnknownQuirk, ENDING_S, ERROR_WORDS, HOMING_S};
use crate::printer::journal::JournalEntry;
use crate::printer::lampshade::mock::{Faults, MockError};
use crate::printer::pty::{MockThread, Pty};
use nix::poll::{PollFd, PollFlags, PollTimeout};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::Write;
use std::os::fd::AsFd;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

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
        let open = |p: &Option<PathBuf>| {
            append_to(p).map_err(|e| MockError::Journal {
                path: p.clone().unwrap_or_default(),
                detail: e.to_string(),
            })
        };
        let (journal_file, log_file) = (open(&o.journal)?, open(&o.command_log)?);
        let reattach = Arc::new(AtomicBool::new(false));
        let journal = Arc::new(Mutex::new(Vec::new()));
        let commands = Arc::new(Mutex::new(Vec::new()));
        let faults = BoardFaults {
            disconnect_at: o.faults.disconnect_at,
            reboot_at: o.faults.reboot_at,
            error_at: o.faults.error_at,
        };
        let mut b = Board {
            listing: list(&o.storage),
            sim: BoardSim::new(o.time_scale, o.quirk, faults, journal_file, journal.clone()),
            o: o.clone(),
            pty,
            line: Vec::new(),
            log_file,
            commands: commands.clone(),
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

struct Board {
    o: ChituMockOptions,
    pty: Pty,
    line: Vec<u8>,
    listing: BTreeMap<String, u64>,
    sim: BoardSim,
    log_file: Option<File>,
    commands: Arc<Mutex<Vec<String>>>,
}

impl Board {
    fn run(&mut self, stop: &AtomicBool, reattach: &AtomicBool) {
        let mut buf = [0u8; 1024];
        while !stop.load(Ordering::Relaxed) {
            if reattach.swap(false, Ordering::Relaxed) {
                self.listing = list(&self.o.storage);
            }
            let struck = self.sim.tick();
            self.wire(struck);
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

    /// What the pty does about faults that struck the board.
    fn wire(&mut self, struck: Vec<Struck>) {
        for s in struck {
            match s {
                // The old pair closes here: the host sees a hang-up and must reopen the link.
                Struck::Disconnect => {
                    if let Ok(p) = Pty::open(&self.o.link) {
                        self.pty = p;
                    }
                }
                Struck::Reboot => self.reboot(),
                Struck::Error => self.say(&format!("{ERROR_WORDS}\r\n")),
            }
        }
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
                let struck = self.sim.tick();
                self.wire(struck);
                self.say(&format!("ok X:0.000000 Y:0.000000 Z:{:.6} E:0.000000\r\n", self.sim.z()))
            }
            "M4006" => self.say(&format!("ok '{}'\r\n", self.sim.selected().unwrap_or(""))),
            "M23" => {
                let name = arg.trim_start_matches('/');
                match self.listing.get(name) {
                    Some(size) => {
                        self.say(&format!("File opened:/{name} Size:{size}\r\nFile selected\r\n{OK}"));
                        self.sim.select(name);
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
                if self.sim.printing().is_some() {
                    return self.say(&format!("Error:printing now!\r\n{OK}"));
                }
                if self.sim.selected() != Some(name.as_str()) || !self.listing.contains_key(&name) {
                    return self.say(&format!("//############Error!cann't open file {name}!\r\n{OK}"));
                }
                // A `.goo` on the drive is a print that never starts.
                match self.sim.start(&self.o.storage.join(&name), &name) {
                    Ok(()) => self.say(OK),
                    Err(StartRefused::Unreadable(e)) => self.say(&format!("Error:{e}\r\n{OK}")),
                    Err(StartRefused::Printing) => self.say(&format!("Error:printing now!\r\n{OK}")),
                    Err(StartRefused::NotItsFormat) => {
                        self.say(&format!("//############Error!cann't open file {name}!\r\n{OK}"))
                    }
                }
            }
            "M25" => match self.sim.pause() {
                true => self.say(OK),
                false => self.say(NOT_PRINTING),
            },
            "M24" => {
                self.sim.resume();
                self.say(OK)
            }
            "M33" => match self.sim.stop() {
                true => self.say(OK),
                false => self.say(NOT_PRINTING),
            },
            "M6040" => self.reboot(),
            _ => self.say(OK),
        }
    }

    fn status(&mut self) {
        if self.sim.quirk() == Quirk::BrokenM4000 {
            return self.say("ok N:0\r\n");
        }
        // The state as of now: a layer shorter than a loop turn is not seen as still running.
        let (c, struck) = self.sim.counter();
        self.wire(struck);
        let (f, a, b, paused) = match c {
            None => ("0/0", 0, 0, 0),
            Some(c) => ("256/256", c.counter, c.size, u8::from(c.paused)),
        };
        let z = self.sim.z();
        self.say(&format!("ok B:0/0 X:0.000 Y:0.000 Z:{z:.3} F:{f} D:{a}/{b}/{paused} \r\n"));
    }

    fn reboot(&mut self) {
        // A reboot forgets the print and the selection, and reads the drive afresh.
        self.sim.reboot();
        self.listing = list(&self.o.storage);
    }
}
