//! The ChiTu board both ChiTu mocks simulate, whichever wire stands in front of it (the serial
//! mock's pty, the network mock's UDP port): the file it prints on its own clock, the `M4000` byte
//! counter, pause / resume / stop, the selected file, Z, the journal of exposed layers, and the
//! faults that strike after a layer. Each mock keeps only what its wire does: how commands come
//! in, how replies go out, and what a disconnect or a reboot does to the link.

use crate::printer::journal::{self, JournalEntry};
use crate::slice::format::JobReader;
use std::fs::File;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Printer seconds a board homes before the first layer (it reports `D:0/size` meanwhile).
pub const HOMING_S: f64 = 2.0;
/// Printer seconds a board ends a print after its last layer (it reports the whole file read
/// meanwhile), unless [`Quirk::IdleAtEnd`]; then it is idle, the file still selected.
pub const ENDING_S: f64 = 2.0;
/// What the board says when the `error-at` fault pauses it.
pub const ERROR_WORDS: &str = "Error:Resin level low, print paused";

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

/// The faults that strike a board after a layer finished (each once).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BoardFaults {
    /// The link goes away after this layer (how, the wire says); the board prints on.
    pub disconnect_at: Option<u32>,
    /// The board reboots after this layer: it forgets the print and the selected file.
    pub reboot_at: Option<u32>,
    /// The board pauses after this layer with [`ERROR_WORDS`].
    pub error_at: Option<u32>,
}

/// A fault that struck after a layer: what the wire in front of the board must do about it (the
/// board itself already rebooted or paused).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Struck {
    /// The link goes away.
    Disconnect,
    /// The board rebooted.
    Reboot,
    /// The board paused; the wire says [`ERROR_WORDS`].
    Error,
}

/// Why the board does not start a file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum StartRefused {
    /// It prints already.
    Printing,
    /// The file is not of a format the firmware opens ([`crate::printer::chitu_board::READS`]).
    NotItsFormat,
    /// The file cannot be read, in words.
    Unreadable(String),
}

/// What a board's `M4000` shows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Counter {
    /// `D:a` (bytes read, or remaining with [`Quirk::BytesRemaining`]).
    pub counter: u64,
    /// `D:…/b`: the file's size.
    pub size: u64,
    /// The print is paused.
    pub paused: bool,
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

/// A ChiTu board's print clock and state, behind whichever wire.
pub struct BoardSim {
    time_scale: f64,
    quirk: Quirk,
    faults: BoardFaults,
    /// disconnect, reboot, error fired.
    fired: [bool; 3],
    print: Option<Print>,
    selected: Option<String>,
    z: f32,
    journal_file: Option<File>,
    journal: Arc<Mutex<Vec<JournalEntry>>>,
}

/// Open `path` for appending (the journal, a command log), creating it.
pub fn append_to(path: &Option<PathBuf>) -> std::io::Result<Option<File>> {
    path.as_ref().map(|p| std::fs::OpenOptions::new().create(true).append(true).open(p)).transpose()
}

impl BoardSim {
    /// A board running `time_scale` times real speed, journaling each exposed layer to
    /// `journal_file` (where given) and `journal`.
    pub fn new(
        time_scale: f64,
        quirk: Quirk,
        faults: BoardFaults,
        journal_file: Option<File>,
        journal: Arc<Mutex<Vec<JournalEntry>>>,
    ) -> BoardSim {
        BoardSim {
            time_scale,
            quirk,
            faults,
            fired: [false; 3],
            print: None,
            selected: None,
            z: 0.0,
            journal_file,
            journal,
        }
    }

    /// The firmware behaviour reproduced.
    pub fn quirk(&self) -> Quirk {
        self.quirk
    }

    /// Printer seconds as real time at this board's time scale.
    pub fn real(&self, printer_s: f64) -> Duration {
        Duration::from_secs_f64((printer_s * self.time_scale).max(0.0))
    }

    /// The selected file (`M4006`).
    pub fn selected(&self) -> Option<&str> {
        self.selected.as_deref()
    }

    /// Select `name` (`M23`).
    pub fn select(&mut self, name: &str) {
        self.selected = Some(name.to_string());
    }

    /// The file printing, if any.
    pub fn printing(&self) -> Option<&str> {
        self.print.as_ref().map(|p| p.name.as_str())
    }

    /// Z as of the last [`tick`](BoardSim::tick) (`M114` ticks first).
    pub fn z(&self) -> f32 {
        self.z
    }

    /// Start printing the job file `name` at `path` (`M6030`); it becomes the selected file.
    pub fn start(&mut self, path: &Path, name: &str) -> Result<(), StartRefused> {
        if self.print.is_some() {
            return Err(StartRefused::Printing);
        }
        let reader = crate::slice::format::open(path).map_err(|e| StartRefused::Unreadable(e.to_string()))?;
        // The firmware opens only its own formats (mariner refuses others too).
        if !crate::printer::chitu_board::READS.contains(&reader.header().format.format) {
            return Err(StartRefused::NotItsFormat);
        }
        let size = std::fs::metadata(path).map_err(|e| StartRefused::Unreadable(e.to_string()))?.len();
        self.selected = Some(name.to_string());
        self.print = Some(Print {
            name: name.to_string(),
            spans: reader.layer_spans(),
            reader,
            size,
            layer: None,
            ending: false,
            phase_end: Instant::now() + self.real(HOMING_S),
            paused: None,
        });
        Ok(())
    }

    /// What `M4000` shows as of now (`None`: idle), and the faults that struck meanwhile.
    pub fn counter(&mut self) -> (Option<Counter>, Vec<Struck>) {
        let struck = self.tick();
        let c = self.print.as_ref().map(|p| {
            let read = if p.ending { p.size } else { p.layer.map_or(0, |l| p.spans[l as usize].end) };
            let counter = if self.quirk == Quirk::BytesRemaining { p.size - read } else { read };
            Counter { counter, size: p.size, paused: p.paused.is_some() }
        });
        (c, struck)
    }

    /// Pause (`M25`); false when nothing prints or it is paused already.
    pub fn pause(&mut self) -> bool {
        match &mut self.print {
            Some(p) if p.paused.is_none() => {
                p.paused = Some(p.phase_end.saturating_duration_since(Instant::now()));
                true
            }
            _ => false,
        }
    }

    /// Resume (`M24`): the phase paused goes on for the time it had left.
    pub fn resume(&mut self) {
        if let Some(p) = &mut self.print {
            if let Some(left) = p.paused.take() {
                p.phase_end = Instant::now() + left;
            }
        }
    }

    /// Stop (`M33`); false when nothing prints.
    pub fn stop(&mut self) -> bool {
        self.print.take().is_some()
    }

    /// Reboot: the print, the selection and Z are forgotten.
    pub fn reboot(&mut self) {
        self.print = None;
        self.selected = None;
        self.z = 0.0;
    }

    /// Run every phase that has ended by now (layers shorter than a loop turn included); the
    /// faults that struck, for the wire to act on.
    pub fn tick(&mut self) -> Vec<Struck> {
        let mut struck = Vec::new();
        while self.step(&mut struck) {}
        struck
    }

    /// End the phase running if its time is up; true when one ended.
    fn step(&mut self, struck: &mut Vec<Struck>) -> bool {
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
        if next >= layers {
            if self.quirk == Quirk::IdleAtEnd {
                self.print = None;
                return false;
            }
            let end = Instant::now() + self.real(ENDING_S);
            if let Some(p) = &mut self.print {
                p.ending = true;
                p.phase_end = end;
            }
            return true;
        }
        let Some(p) = &mut self.print else { return false };
        let secs = p.reader.layer_settings(next).map_or(0.0, |l| l.seconds());
        p.layer = Some(next);
        p.phase_end = Instant::now() + Duration::from_secs_f64((secs * self.time_scale).max(0.0));
        if let Some(index) = finished {
            self.faults_after(index, struck);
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

    fn faults_after(&mut self, index: u32, struck: &mut Vec<Struck>) {
        let f = self.faults;
        if f.disconnect_at == Some(index) && !self.fired[0] {
            self.fired[0] = true;
            struck.push(Struck::Disconnect);
        }
        if f.reboot_at == Some(index) && !self.fired[1] {
            self.fired[1] = true;
            self.reboot();
            struck.push(Struck::Reboot);
        }
        if f.error_at == Some(index) && !self.fired[2] && self.pause() {
            self.fired[2] = true;
            struck.push(Struck::Error);
        }
    }
}
