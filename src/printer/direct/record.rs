//! The host's durable record of one direct-drive print's light, for the proof after a crash.
//!
//! For a host-driven printer the host's own record is the only proof of which layer finished, and
//! the farm saves its record only after a layer's event: a `kill -9` between the board's `ok` to a
//! light-off and that save loses the layer (issue 33). So the driver keeps this record itself, one
//! line each, written and fsynced in order:
//!
//! - `print <id>`: the print the record is about (written afresh when a print begins);
//! - `lit <k>` *before* layer k's light-on is sent: from here on layer k may be lit;
//! - `off <k>` once the board acknowledged layer k's light-off (or the panel went black): layer k
//!   is exposed and over.
//!
//! After a restart the last line tells: `off k` proves layer k finished; `lit k` says layer k may
//! have been lit, so it must never be exposed again. A line cut short by the crash is not counted:
//! a `lit` cut short was never followed by its light-on.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

/// What a print's record says about its light.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LightState {
    /// The print began and no light-on was written ahead yet: nothing was lit.
    Dark,
    /// Layer k's light-on may have reached the board; its light-off was never acknowledged.
    MaybeLit(u32),
    /// Layer k's light-off was acknowledged: layers up to k are finished.
    Off(u32),
}

impl LightState {
    /// The last layer the record proves finished.
    pub fn last_finished(self) -> Option<u32> {
        match self {
            LightState::Dark => None,
            LightState::MaybeLit(k) => k.checked_sub(1),
            LightState::Off(k) => Some(k),
        }
    }
}

/// A record that cannot be written or read, naming its file.
#[derive(Debug, thiserror::Error)]
#[error("light record {}: {what}", path.display())]
pub struct RecordError {
    /// The record's file.
    pub path: PathBuf,
    /// What failed.
    pub what: String,
}

/// A print's record, open for appending.
#[derive(Debug)]
pub struct LightRecord {
    path: PathBuf,
    file: File,
}

impl LightRecord {
    /// Start the record of print `print` at `path` afresh (another print's record there is
    /// replaced); durable, with its directory entry, when this returns.
    pub fn begin(path: &Path, print: &str) -> Result<LightRecord, RecordError> {
        let fail =
            |what: &str, e: std::io::Error| RecordError { path: path.into(), what: format!("{what}: {e}") };
        let mut file = File::create(path).map_err(|e| fail("cannot create it", e))?;
        file.write_all(format!("print {print}\n").as_bytes()).map_err(|e| fail("cannot write it", e))?;
        file.sync_all().map_err(|e| fail("cannot sync it", e))?;
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            File::open(dir).and_then(|d| d.sync_all()).map_err(|e| fail("cannot sync its directory", e))?;
        }
        Ok(LightRecord { path: path.into(), file })
    }

    /// Go on appending to the record at `path` (after [`LightRecord::read`] found it this print's).
    pub fn reopen(path: &Path) -> Result<LightRecord, RecordError> {
        let file = OpenOptions::new()
            .append(true)
            .open(path)
            .map_err(|e| RecordError { path: path.into(), what: format!("cannot open it to append: {e}") })?;
        Ok(LightRecord { path: path.into(), file })
    }

    /// Layer `k`'s light-on is about to be sent; durable when this returns.
    pub fn lit(&mut self, k: u32) -> Result<(), RecordError> {
        self.append(&format!("lit {k}\n"))
    }

    /// The board acknowledged layer `k`'s light-off; durable when this returns.
    pub fn off(&mut self, k: u32) -> Result<(), RecordError> {
        self.append(&format!("off {k}\n"))
    }

    fn append(&mut self, line: &str) -> Result<(), RecordError> {
        // fdatasync: the data and the length it grew to, which is all a reader needs.
        self.file.write_all(line.as_bytes()).and_then(|()| self.file.sync_data()).map_err(|e| RecordError {
            path: self.path.clone(),
            what: format!("cannot write `{}`: {e}", line.trim_end()),
        })
    }

    /// What the record at `path` says about print `print`; `None` when there is no record, or it
    /// is another print's (this one never began writing it).
    pub fn read(path: &Path, print: &str) -> Result<Option<LightState>, RecordError> {
        let bytes = match std::fs::read(path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(RecordError { path: path.into(), what: format!("cannot read it: {e}") }),
        };
        let text = String::from_utf8_lossy(&bytes);
        // Only whole lines count: the last one may have been cut short by the crash.
        let whole = text.rfind('\n').map_or("", |end| &text[..end]);
        let mut lines = whole.split('\n');
        if lines.next().and_then(|l| l.strip_prefix("print ")) != Some(print) {
            return Ok(None);
        }
        let mut state = LightState::Dark;
        for (n, line) in lines.enumerate() {
            let layer = |word: &str| line.strip_prefix(word).and_then(|k| k.parse::<u32>().ok());
            state = match (layer("lit "), layer("off ")) {
                (Some(k), _) => LightState::MaybeLit(k),
                (_, Some(k)) => LightState::Off(k),
                _ => {
                    return Err(RecordError {
                        path: path.into(),
                        what: format!("line {}: `{line}` is not `lit K` or `off K`", n + 2),
                    })
                }
            };
        }
        Ok(Some(state))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_last_whole_line_says_what_may_be_lit_and_what_finished() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("light");
        assert_eq!(LightRecord::read(&path, "a.c0").unwrap(), None, "no record");
        let mut r = LightRecord::begin(&path, "a.c0").unwrap();
        assert_eq!(LightRecord::read(&path, "a.c0").unwrap(), Some(LightState::Dark));
        assert_eq!(LightRecord::read(&path, "a.c1").unwrap(), None, "another print's record");
        r.lit(0).unwrap();
        assert_eq!(LightRecord::read(&path, "a.c0").unwrap(), Some(LightState::MaybeLit(0)));
        r.off(0).unwrap();
        r.lit(1).unwrap();
        let s = LightRecord::read(&path, "a.c0").unwrap().unwrap();
        assert_eq!((s, s.last_finished()), (LightState::MaybeLit(1), Some(0)));
        drop(r);
        let mut r = LightRecord::reopen(&path).unwrap();
        r.off(1).unwrap();
        let s = LightRecord::read(&path, "a.c0").unwrap().unwrap();
        assert_eq!((s, s.last_finished()), (LightState::Off(1), Some(1)));
        // A line cut short by a crash is not counted; a whole line that is not ours is an error.
        std::fs::OpenOptions::new().append(true).open(&path).unwrap().write_all(b"lit 2").unwrap();
        assert_eq!(LightRecord::read(&path, "a.c0").unwrap(), Some(LightState::Off(1)));
        std::fs::OpenOptions::new().append(true).open(&path).unwrap().write_all(b"x\n").unwrap();
        let e = LightRecord::read(&path, "a.c0").unwrap_err().to_string();
        assert!(e.contains("light") && e.contains("line 6") && e.contains("lit 2x"), "{e}");
        // A new print replaces the record.
        LightRecord::begin(&path, "a.c1").unwrap();
        assert_eq!(LightRecord::read(&path, "a.c1").unwrap(), Some(LightState::Dark));
        assert_eq!(LightRecord::read(&path, "a.c0").unwrap(), None);
    }
}
