//! Anycubic Photon Workshop files (`.pwmo`, `.pwms`, `.pwmx`, `.pwma`, `.pwmb`, `.pm3`, `.pm3n`, `.pm4n`, `.pm5`, `.pm5s`).
//!
//! Layout (little-endian throughout): a file mark (`ANYCUBIC`, the file version, the number of
//! tables and their addresses), then named sections — `HEADER`, `PREVIEW` (224 × 168 RGB565), from
//! version 515 a grey-level table, `LAYERDEF` (one 32-byte entry per layer: data address and
//! length, lift, exposure, layer height), from 516 `EXTRA` (two-stage lift and retract) and
//! `MACHINE` (name, display, build height), from 517 a software block and `MODEL` (the part's
//! bounds), from 518 `SUBIMGS` (a second table of the layer data) — and the layer images in the
//! "PW0" run-length code with 16 grey levels ([`rle`]).
//!
//! Facts from UVtools `UVtools.Core/FileFormats/AnycubicFile.cs` (formerly
//! `PhotonWorkshopFile.cs`), its `Scripts/010 Editor/PhotonWorkshop.bt` and printer profiles
//! (`PrusaSlicer/printer/Anycubic *.ini`), and PrusaSlicer `src/libslic3r/Format/AnycubicSLA.cpp`
//! (which writes version 1); no code was taken from either (AGPL).
//!
//! Split like [`super::goo`]: the sections ([`header`]), the layer images ([`rle`]), the preview
//! ([`preview`]) and the file written and read layer by layer ([`file`]).

pub mod file;
pub mod header;
pub mod preview;
pub mod rle;

pub use file::{PwsReader, PwsWriter};

use super::{Format, FormatError, JobHeader, JobReader, JobWriter};
use std::path::Path;

/// The file mark's first 12 bytes.
pub const MARK: &[u8; 12] = b"ANYCUBIC\0\0\0\0";

/// The file versions this module reads (and writes where [`Format::versions`] lists them).
pub const VERSIONS: [u32; 5] = [1, 515, 516, 517, 518];

/// What one Photon Workshop printer model is, as the sources give it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Machine {
    /// The format (extension) its files have.
    pub format: Format,
    /// The model name (UVtools' machine names, the `MACHINE` section's name).
    pub name: &'static str,
    /// Display resolution (x, y), pixels.
    pub resolution_px: [u32; 2],
    /// Display size (x, y), mm.
    pub display_mm: [f32; 2],
    /// Build height, mm.
    pub z_max_mm: f32,
}

/// The model each format is for: UVtools' PrusaSlicer printer profiles (`display_pixels_*`,
/// `display_width/height`, `max_print_height`) and its machine-name table. `.pwmb` is shared by
/// the Mono X 6K and the M3 Plus (same panel); UVtools names it for both.
pub const MACHINES: [Machine; 10] = [
    m(Format::Pwmo, "Photon Mono", [1620, 2560], [82.62, 130.56], 165.0),
    m(Format::Pwms, "Photon Mono SE", [1620, 2560], [82.62, 130.56], 160.0),
    m(Format::Pwmx, "Photon Mono X", [3840, 2400], [192.0, 120.0], 245.0),
    m(Format::Pwma, "Photon Mono 4K", [3840, 2400], [134.4, 84.0], 165.0),
    m(Format::Pwmb, "Photon Mono X 6K / M3 Plus", [5760, 3600], [198.15, 123.84], 245.0),
    m(Format::Pm3, "Photon M3", [4096, 2560], [163.84, 102.4], 180.0),
    m(Format::Pm3n, "Photon Mono 2", [4096, 2560], [143.36, 89.6], 165.0),
    m(Format::Pm4n, "Photon Mono 4", [9024, 5120], [153.408, 87.04], 165.0),
    m(Format::Pm5, "Photon Mono M5", [11520, 5120], [218.88, 122.88], 200.0),
    m(Format::Pm5s, "Photon Mono M5s", [11520, 5120], [218.88, 122.88], 200.0),
];

const fn m(format: Format, name: &'static str, res: [u32; 2], mm: [f32; 2], z: f32) -> Machine {
    Machine { format, name, resolution_px: res, display_mm: mm, z_max_mm: z }
}

/// The model a Photon Workshop format is for (`None` for other formats).
pub fn machine(format: Format) -> Option<&'static Machine> {
    MACHINES.iter().find(|m| m.format == format)
}

/// Whether a file's first bytes are a Photon Workshop file mark.
pub(crate) fn sniff(head: &[u8]) -> bool {
    head.len() >= MARK.len() && head[..MARK.len()] == MARK[..]
}

/// A writer for `header.format` (a Photon Workshop format) at `path`.
pub(crate) fn create(path: &Path, header: &JobHeader) -> Result<Box<dyn JobWriter>, FormatError> {
    Ok(Box::new(PwsWriter::create(path, header)?))
}

/// Open a Photon Workshop file; `named` is the format the extension names.
pub(crate) fn open(path: &Path, named: Option<Format>) -> Result<Box<dyn JobReader>, FormatError> {
    Ok(Box::new(PwsReader::open(path, named)?))
}
