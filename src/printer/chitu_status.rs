//! What a ChiTu board's `M4000` says (over its UART or its UDP port alike), and which layer of the
//! job its byte counter is in.
//!
//! The board reports progress as a byte offset into the file it prints (`D:a/b/paused`), not as a
//! layer; the host maps it through the `.goo`'s own layer table. Some firmware counts bytes read,
//! some bytes remaining: successive samples tell them apart.

use crate::printer::ends::Plan;
use crate::slice::format::FormatError;
use std::ops::Range;
use std::path::Path;

/// The `D:` field of an `M4000` reply.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum BoardStatus {
    /// `b = 0`: no file is printing.
    Idle,
    /// A file of `total` bytes is printing; `counter` is as the firmware reports it.
    Printing {
        /// Bytes read, or bytes remaining, depending on the firmware.
        counter: u64,
        /// The file's size.
        total: u64,
        /// The board holds the print paused.
        paused: bool,
    },
}

/// The `D:a/b/paused` field of an `M4000` reply, or `None` when the reply has none (broken firmware,
/// or one of the board's unsolicited `ok`s answered in its place).
pub(crate) fn parse_m4000(reply: &str) -> Option<BoardStatus> {
    let d = reply.split_whitespace().find_map(|w| w.strip_prefix("D:"))?;
    let mut it = d.split('/');
    let counter: u64 = it.next()?.parse().ok()?;
    let total: u64 = it.next()?.parse().ok()?;
    let paused = match it.next()? {
        "1" => true,
        "0" => false,
        _ => return None,
    };
    if total == 0 {
        return Some(BoardStatus::Idle);
    }
    Some(BoardStatus::Printing { counter, total, paused })
}

/// The file name in an `M4006` reply (`ok 'name'`, sometimes `ok '/name'`); `None` when it names none.
pub(crate) fn parse_m4006(reply: &str) -> Option<String> {
    let start = reply.find('\'')? + 1;
    let end = start + reply[start..].find('\'')?;
    let name = reply[start..end].trim_start_matches('/');
    (!name.is_empty()).then(|| name.to_string())
}

/// Z in an `M114` reply (`ok X:0.000 Y:0.000 Z:12.300 E:0.000`; the first `Z:`, before any
/// step counts), `None` when it gives none.
pub(crate) fn parse_z(reply: &str) -> Option<f32> {
    reply.split_whitespace().find_map(|w| w.strip_prefix("Z:"))?.parse().ok().filter(|z: &f32| z.is_finite())
}

/// The firmware version in an `M4002` reply (`ok V4.3.4_LCDC`).
pub(crate) fn parse_m4002(reply: &str) -> Option<String> {
    let v = reply.trim().strip_prefix("ok ")?.trim();
    (!v.is_empty() && v.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '.'))
        .then(|| v.to_string())
}

/// How the firmware counts the `D:` bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Counting {
    /// Not known yet (no two distinct samples).
    Unknown,
    /// `a` grows from 0 to the file size.
    Read,
    /// `a` falls from the file size to 0.
    Remaining,
}

/// Tells bytes-read from bytes-remaining firmware from successive samples of one print.
#[derive(Clone, Debug)]
pub(crate) struct CounterSense {
    counting: Counting,
    last: Option<u64>,
}

impl CounterSense {
    /// For a print just started by the host: the first sample alone decides when it is at an end
    /// (0 means read, the file size means remaining: a new print is at its beginning).
    pub(crate) fn new_print() -> CounterSense {
        CounterSense { counting: Counting::Unknown, last: None }
    }

    /// For a print met mid-way whose firmware's counting is already known (`Unknown`: learn it).
    pub fn known(counting: Counting) -> CounterSense {
        CounterSense { counting, last: None }
    }

    /// How the firmware counts, as far as the samples so far tell.
    pub(crate) fn counting(&self) -> Counting {
        self.counting
    }

    /// Take one sample (`fresh`: the host just started this print) and return the bytes read, once known.
    pub(crate) fn bytes_read(&mut self, counter: u64, total: u64, fresh: bool) -> Option<u64> {
        if self.counting == Counting::Unknown {
            match self.last {
                Some(prev) if counter > prev => self.counting = Counting::Read,
                Some(prev) if counter < prev => self.counting = Counting::Remaining,
                _ if fresh && counter == 0 => self.counting = Counting::Read,
                _ if fresh && counter == total => self.counting = Counting::Remaining,
                _ => {}
            }
        }
        self.last = Some(counter);
        match self.counting {
            Counting::Unknown => None,
            Counting::Read => Some(counter.min(total)),
            Counting::Remaining => Some(total.saturating_sub(counter)),
        }
    }
}

/// The job's layer table: where each layer lies in the file and how long the printer takes for it.
#[derive(Clone, Debug, PartialEq)]
pub struct LayerTable {
    spans: Vec<Range<u64>>,
    seconds: Vec<f64>,
    /// Z of the last layer and of the one below it (mm).
    top_z: Option<(f32, f32)>,
    /// The file's size in bytes.
    pub file_len: u64,
}

impl LayerTable {
    /// Read the table of the job file at `path` (layer settings only, no masks).
    pub fn open(path: &Path) -> Result<LayerTable, FormatError> {
        let mut r = crate::slice::format::open(path)?;
        let spans = r.layer_spans();
        let mut zs = Vec::with_capacity(r.layer_count() as usize);
        let seconds = (0..r.layer_count())
            .map(|i| {
                r.layer_settings(i).map(|l| {
                    zs.push(l.z_mm);
                    l.seconds()
                })
            })
            .collect::<Result<_, _>>()?;
        let top_z = match zs.as_slice() {
            [] => None,
            [top] => Some((*top, 0.0)),
            [.., below, top] => Some((*top, *below)),
        };
        let file_len = std::fs::metadata(path).map_err(FormatError::io(path))?.len();
        Ok(LayerTable { spans, seconds, top_z, file_len })
    }

    #[cfg(test)]
    /// A table from spans and layer times (for tests).
    pub(crate) fn from_parts(spans: Vec<Range<u64>>, seconds: Vec<f64>, file_len: u64) -> LayerTable {
        LayerTable { spans, seconds, top_z: None, file_len }
    }

    /// The job as the end-of-print judgement needs it.
    pub(crate) fn plan(&self) -> Plan<'_> {
        Plan { layers: self.layers(), seconds: &self.seconds, top_z: self.top_z }
    }

    /// Layers in the job.
    pub fn layers(&self) -> u32 {
        self.spans.len() as u32
    }

    /// The layer the printer is on after reading `bytes_read` bytes: the layer whose data holds the
    /// last byte read (`None` before the first layer's data). The board reads a layer whole before
    /// exposing it, so the layers before it are finished.
    pub(crate) fn layer_at(&self, bytes_read: u64) -> Option<u32> {
        if bytes_read == 0 {
            return None;
        }
        let last = bytes_read - 1;
        // Spans are sorted and contiguous: the first span ending past the last byte holds it.
        let i = self.spans.partition_point(|s| s.end <= last);
        match self.spans.get(i) {
            Some(s) if s.start <= last => Some(i as u32),
            Some(_) => None,
            None => Some(self.layers().saturating_sub(1)).filter(|_| !self.spans.is_empty()),
        }
    }

    /// How a lone counter sample counts, when it falls exactly on a layer's end one way and not the
    /// other (boards report the offset after the layer they read, as mariner's lookup relies on).
    pub(crate) fn counting_of(&self, counter: u64, total: u64) -> Counting {
        let at_end = |b: u64| self.spans.binary_search_by_key(&b, |s| s.end).is_ok();
        match (at_end(counter), at_end(total.saturating_sub(counter))) {
            (true, false) => Counting::Read,
            (false, true) => Counting::Remaining,
            _ => Counting::Unknown,
        }
    }

    /// Printer seconds of layers `from..to`.
    pub fn seconds(&self, from: u32, to: u32) -> f64 {
        let to = (to as usize).min(self.seconds.len());
        let from = (from as usize).min(to);
        self.seconds[from..to].iter().sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn m4000_replies_seen_in_the_field_parse() {
        // Replies as mariner's tests record them from real boards.
        assert_eq!(parse_m4000("ok B:0/0 X:0.000 Y:0.000 Z:8.233 F:0/0 D:0/0/1 "), Some(BoardStatus::Idle));
        assert_eq!(
            parse_m4000("ok B:0/0 X:0.000 Y:0.000 Z:0.100 F:256/256 D:76903/11494803/0 "),
            Some(BoardStatus::Printing { counter: 76903, total: 11494803, paused: false })
        );
        assert_eq!(
            parse_m4000("ok B:0/0 X:0.000 Y:0.000 Z:78.000 F:256/256 D:5957675/11494803/1"),
            Some(BoardStatus::Printing { counter: 5957675, total: 11494803, paused: true })
        );
        assert_eq!(parse_m4000("ok N:0"), None);
        assert_eq!(parse_m4000("ok D:12/x/0"), None);
        assert_eq!(parse_m4000("ok D:12/40"), None);
    }

    #[test]
    fn m4006_and_m4002_replies_parse() {
        assert_eq!(parse_m4006("ok 'LittleBBC.ctb'").as_deref(), Some("LittleBBC.ctb"));
        assert_eq!(parse_m4006("ok '/subdir/a.goo'").as_deref(), Some("subdir/a.goo"));
        assert_eq!(parse_m4006("ok ''"), None);
        assert_eq!(parse_m4006("ok N:0"), None);
        assert_eq!(parse_m4002("ok V4.3.4_LCDC").as_deref(), Some("V4.3.4_LCDC"));
        assert_eq!(parse_m4002("ok N:0"), None);
        assert_eq!(parse_z("ok X:0.000 Y:0.000 Z:12.300 E:0.000"), Some(12.3));
        assert_eq!(parse_z("X:0.00 Y:0.00 Z:10.00 E:0.00 Count X:0 Y:0 Z:16000"), Some(10.0));
        assert_eq!(parse_z("ok N:0"), None);
    }

    fn table() -> LayerTable {
        // Header 100 bytes, then layers of 10, 20 and 5 bytes, then an 11-byte ending.
        LayerTable::from_parts(vec![100..110, 110..130, 130..135], vec![1.0, 2.0, 3.0], 146)
    }

    #[test]
    fn a_byte_offset_maps_to_the_layer_whose_data_holds_it() {
        let t = table();
        assert_eq!(t.layer_at(0), None);
        assert_eq!(t.layer_at(100), None, "only the header read");
        assert_eq!(t.layer_at(101), Some(0));
        assert_eq!(t.layer_at(110), Some(0), "layer 0 read through its last byte");
        assert_eq!(t.layer_at(111), Some(1));
        assert_eq!(t.layer_at(130), Some(1));
        assert_eq!(t.layer_at(135), Some(2));
        assert_eq!(t.layer_at(146), Some(2), "the ending belongs to no layer: still the last");
        assert_eq!(t.seconds(1, 3), 5.0);
        assert_eq!(t.counting_of(130, 146), Counting::Read);
        assert_eq!(t.counting_of(16, 146), Counting::Remaining);
        assert_eq!(t.counting_of(120, 146), Counting::Unknown);
        assert_eq!(t.seconds(0, 99), 6.0);
    }

    #[test]
    fn successive_samples_tell_read_from_remaining() {
        let mut s = CounterSense::new_print();
        assert_eq!(s.bytes_read(0, 146, true), Some(0));
        assert_eq!(s.counting(), Counting::Read);
        assert_eq!(s.bytes_read(110, 146, false), Some(110));

        let mut s = CounterSense::new_print();
        assert_eq!(s.bytes_read(146, 146, true), Some(0), "a fresh print at the file size counts down");
        assert_eq!(s.counting(), Counting::Remaining);
        assert_eq!(s.bytes_read(36, 146, false), Some(110));

        // Met mid-print (after a restart): nothing until the counter moves.
        let mut s = CounterSense::new_print();
        assert_eq!(s.bytes_read(110, 146, false), None);
        assert_eq!(s.bytes_read(110, 146, false), None);
        assert_eq!(s.bytes_read(130, 146, false), Some(130));
        assert_eq!(s.counting(), Counting::Read);
        let mut s = CounterSense::new_print();
        assert_eq!(s.bytes_read(36, 146, false), None);
        assert_eq!(s.bytes_read(16, 146, false), Some(130));
        assert_eq!(s.counting(), Counting::Remaining);
    }
}
