//! Anycubic Photon Workshop files (`.pwmo`, `.pwms`, `.pwmx`, `.pwma`, `.pwmb`, `.pm3`, `.pm3n`, `.pm4n`, `.pm5`, `.pm5s`).

use super::{Format, FormatError, JobHeader, JobReader, JobWriter};
use std::path::Path;

/// Whether a file's first bytes are a Photon Workshop header.
pub(crate) fn sniff(_head: &[u8]) -> bool {
    false
}

/// A writer for `header.format` (a Photon Workshop format) at `path`.
pub(crate) fn create(path: &Path, header: &JobHeader) -> Result<Box<dyn JobWriter>, FormatError> {
    Err(FormatError::Unsupported { path: path.into(), what: format!("{} is not written yet", header.format) })
}

/// Open a Photon Workshop file; `named` is the format the extension names.
pub(crate) fn open(path: &Path, named: Option<Format>) -> Result<Box<dyn JobReader>, FormatError> {
    let _ = named;
    Err(FormatError::Unsupported { path: path.into(), what: "Photon Workshop files are not read yet".into() })
}
