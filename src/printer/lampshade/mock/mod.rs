//! A mock resin printer behind a pseudo-terminal, following docs/printer-protocol.md.
//!
//! One thread owns the pty master and does everything: reads (throttled to `baud_limit`),
//! parses, answers, and runs the layer executor on its own clock (scaled by `time_scale`).
//! The mock keeps the slave end open itself, so a host closing and reopening the port is
//! invisible to it; a `disconnect-at` fault closes the whole pair and makes a new one behind
//! the same symlink, so the host sees a hang-up and must reopen.

mod faults;
mod machine;

use crate::printer::journal::JournalEntry;
use crate::printer::pty::{MockThread, Pty};
pub use faults::Faults;
use machine::Machine;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// The printer the mock pretends to be: what it announces in its `cap:` line.
///
/// Plain data: the CLI fills it from the slicer's printer profiles (one source of truth), so the
/// printer link itself knows no profiles.
#[derive(Debug, Clone, PartialEq)]
pub struct MockModel {
    /// Model name (one word: it goes into the space-separated `cap:` line).
    pub name: String,
    /// Display pixels (x, y).
    pub resolution: (u32, u32),
    /// Pixel pitch (x, y), µm.
    pub pitch_um: (f32, f32),
    /// Z travel, mm.
    pub z_max_mm: f32,
}

impl Default for MockModel {
    /// A plainly fictitious test device, so library users who do not care get something valid.
    fn default() -> Self {
        MockModel { name: "mock".into(), resolution: (1920, 1080), pitch_um: (50.0, 50.0), z_max_mm: 100.0 }
    }
}

/// How to run a mock printer.
#[derive(Debug, Clone)]
pub struct MockOptions {
    /// Where to put the symlink to the pty slave.
    pub link: PathBuf,
    /// Model (resolution and pitch announced).
    pub model: MockModel,
    /// Multiplies every motion and exposure time (0 = instant).
    pub time_scale: f64,
    /// One JSON line per executed layer (or G-code line) is appended here.
    pub journal: Option<PathBuf>,
    /// Throttle received bytes to this line rate (8N1: 10 bits per byte).
    pub baud_limit: Option<u32>,
    /// Faults to inject.
    pub faults: Faults,
    /// Plain G-code mode (for `send`): no layer protocol, every executed line is journaled.
    pub gcode: bool,
    /// Seed of the fault RNG (deterministic faults).
    pub seed: u64,
    /// Layer slots.
    pub slots: u32,
    /// Largest frame payload accepted.
    pub max_payload: u32,
    /// Frames the printer can buffer in flight (announced).
    pub window: u32,
}

impl MockOptions {
    /// Defaults: the fictitious `mock` model, time scale 0.001, 4 slots, 4 KiB frames, window 8, no faults.
    pub fn new(link: impl Into<PathBuf>) -> Self {
        MockOptions {
            link: link.into(),
            model: MockModel::default(),
            time_scale: 0.001,
            journal: None,
            baud_limit: None,
            faults: Faults::default(),
            gcode: false,
            seed: 1,
            slots: 4,
            max_payload: 4096,
            window: 8,
        }
    }
}

/// One executed G-code line (G-code mode), as journaled.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct GcodeEntry {
    /// Line number it arrived with.
    pub line: u32,
    /// The command.
    pub cmd: String,
}

/// Counters a running mock keeps.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MockStats {
    /// Bytes read from the line.
    pub bytes_in: u64,
    /// Good frames received.
    pub frames_ok: u64,
    /// Frames that failed their CRC.
    pub frames_bad: u64,
    /// Bits flipped by the bit-error fault.
    pub bits_flipped: u64,
    /// Acks dropped by the drop-ack fault.
    pub acks_dropped: u64,
    /// Layers executed (journaled).
    pub layers_executed: u32,
    /// Times the executor was ready for the next layer but its slot was empty (after the first layer).
    pub starved: u32,
    /// Total time spent starving, in printer seconds (wall time divided by time scale).
    pub starved_s: f64,
    /// Longest single wait for data, printer seconds.
    pub starved_max_s: f64,
    /// Stalls injected.
    pub stalls: u32,
    /// Largest number of layers held in slots when a layer started (how far ahead the host was).
    pub max_ahead: u32,
    /// Sum over started layers of layers held ahead, for a mean.
    pub sum_ahead: u64,
    /// Disconnects performed.
    pub disconnects: u32,
    /// Reboots performed.
    pub reboots: u32,
    /// Command lines answered with a resend request.
    pub resends_requested: u32,
    /// Executed G-code lines (G-code mode).
    pub gcode_lines: u32,
}

/// A running mock printer; stops when dropped.
pub struct MockPrinter {
    stats: Arc<Mutex<MockStats>>,
    journal: Arc<Mutex<Vec<JournalEntry>>>,
    thread: MockThread,
}

/// Why a mock could not start.
#[derive(Debug, thiserror::Error)]
pub enum MockError {
    /// The pty could not be made or linked.
    #[error(transparent)]
    Pty(#[from] crate::printer::pty::PtyError),
    /// The journal could not be opened.
    #[error("{path}: cannot open the journal: {detail}")]
    Journal {
        /// Journal path.
        path: PathBuf,
        /// OS detail.
        detail: String,
    },
    /// The printer thread could not be started.
    #[error("cannot start the mock printer's thread: {0}")]
    Thread(String),
}

impl MockPrinter {
    /// Make the pty, place the symlink and start the printer thread.
    pub fn spawn(opts: MockOptions) -> Result<MockPrinter, MockError> {
        let pty = Pty::open(&opts.link)?;
        let journal_file = match &opts.journal {
            Some(p) => Some(
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(p)
                    .map_err(|e| MockError::Journal { path: p.clone(), detail: e.to_string() })?,
            ),
            None => None,
        };
        let stats = Arc::new(Mutex::new(MockStats::default()));
        let journal = Arc::new(Mutex::new(Vec::new()));
        let mut m = Machine::new(opts.clone(), pty, journal_file, stats.clone(), journal.clone());
        let thread = MockThread::spawn("mock-printer", &opts.link, move |stop| m.run(stop))
            .map_err(|e| MockError::Thread(e.to_string()))?;
        Ok(MockPrinter { stats, journal, thread })
    }

    /// The symlink a host opens.
    pub fn link(&self) -> &Path {
        self.thread.link()
    }

    /// A snapshot of the counters.
    pub fn stats(&self) -> MockStats {
        self.stats.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// The layers executed so far (the same entries the journal file gets).
    pub fn journal(&self) -> Vec<JournalEntry> {
        self.journal.lock().map(|j| j.clone()).unwrap_or_default()
    }

    /// True while the printer thread runs.
    pub fn is_running(&self) -> bool {
        self.thread.is_running()
    }

    /// Stop the printer and remove its symlink.
    pub fn stop(&mut self) {
        self.thread.stop();
    }
}
