//! The journal every mock printer keeps: one JSON line per exposed layer, so tests can compare
//! what a printer executed with the job file, layer for layer, whatever the back end.

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// One executed layer, as journaled.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JournalEntry {
    /// Job id.
    pub job: String,
    /// Layer index.
    pub index: u32,
    /// Layer top, mm.
    pub z: f32,
    /// Exposure, s.
    pub exposure: f32,
    /// CRC-32 of the mask bytes.
    pub crc: u32,
}

impl JournalEntry {
    /// The entry for `layer` of `job` as a job file gives it (the CRC is of its `.goo` image data,
    /// whatever the file's own encoding).
    pub fn of_layer(job: &str, layer: &crate::job::PrintLayer) -> Self {
        JournalEntry {
            job: job.to_string(),
            index: layer.index,
            z: layer.z_mm,
            exposure: layer.exposure_s,
            crc: crc32fast::hash(&layer.mask),
        }
    }
}

/// Keep `entry`: one JSON line appended to the mock's journal file, when it keeps one, and the
/// in-memory journal the mock's owner reads. A failed write shows as a missing line in the test.
pub fn record(
    entry: JournalEntry,
    file: Option<&mut std::fs::File>,
    shared: &std::sync::Mutex<Vec<JournalEntry>>,
) {
    if let Some(f) = file {
        if let Ok(line) = serde_json::to_string(&entry) {
            use std::io::Write;
            let _ = writeln!(f, "{line}");
        }
    }
    if let Ok(mut j) = shared.lock() {
        j.push(entry);
    }
}

/// Why a journal could not be read back.
#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The journal.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A line is not a journal entry.
    #[error("{path}:{line}: {source}")]
    Line {
        /// The journal.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What was wrong.
        source: serde_json::Error,
    },
}

/// Read a journal file back.
pub fn read_journal(path: &Path) -> Result<Vec<JournalEntry>, JournalError> {
    let text = std::fs::read_to_string(path)
        .map_err(|source| JournalError::Io { path: path.to_path_buf(), source })?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l).map_err(|source| JournalError::Line {
                path: path.to_path_buf(),
                line: i + 1,
                source,
            })
        })
        .collect()
}
