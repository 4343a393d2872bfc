//! Prusa `.sl1` / `.sl1s`: a zip of one PNG per layer and `config.ini`.

use super::{Format, FormatError, JobHeader, JobReader, JobWriter};
use std::path::Path;

/// Whether a file's first bytes are a zip archive.
pub(crate) fn sniff(_head: &[u8]) -> bool {
    false
}

/// A writer for `header.format` (`.sl1` or `.sl1s`) at `path`.
pub(crate) fn create(path: &Path, header: &JobHeader) -> Result<Box<dyn JobWriter>, FormatError> {
    Err(FormatError::Unsupported { path: path.into(), what: format!("{} is not written yet", header.format) })
}

/// Open a zip job file; `named` is the format the extension names.
pub(crate) fn open(path: &Path, named: Option<Format>) -> Result<Box<dyn JobReader>, FormatError> {
    let _ = named;
    Err(FormatError::Unsupported { path: path.into(), what: "zip job files are not read yet".into() })
}
