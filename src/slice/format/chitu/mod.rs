//! Chitubox `.ctb` (v3, v4), `.cbddlp` and `.photon`: the files ChiTu boards print.

use super::{Format, FormatError, JobHeader, JobReader, JobWriter};
use std::path::Path;

/// Whether a file's first bytes are a ChiTu-family header.
pub(crate) fn sniff(_head: &[u8]) -> bool {
    false
}

/// A writer for `header.format` (`.ctb`, `.cbddlp` or `.photon`) at `path`.
pub(crate) fn create(path: &Path, header: &JobHeader) -> Result<Box<dyn JobWriter>, FormatError> {
    Err(FormatError::Unsupported { path: path.into(), what: format!("{} is not written yet", header.format) })
}

/// Open a ChiTu-family file; `named` is the format the extension names.
pub(crate) fn open(path: &Path, named: Option<Format>) -> Result<Box<dyn JobReader>, FormatError> {
    let _ = named;
    Err(FormatError::Unsupported { path: path.into(), what: "ChiTu files are not read yet".into() })
}
