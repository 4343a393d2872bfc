//! Prusa `.sl1` / `.sl1s`: a zip of one 8-bit grey PNG per layer, `config.ini` (what the printer
//! reads), `prusaslicer.ini` (the slicer's settings) and thumbnails.
//!
//! Facts from PrusaSlicer (`src/libslic3r/Format/SL1.cpp`, `SLA/RasterBase.hpp`,
//! `resources/profiles/PrusaResearchSLA.ini`), the printers' firmware (`prusa3d/slafw`:
//! `configs/project.py`, `project/project.py`, the exposure screens) and UVtools' `SL1File.cs`:
//! - layers are `<jobDir>00000.png`, `<jobDir>00001.png` … (jobDir from `config.ini`, five digits);
//!   the firmware prints the PNGs whose names start with jobDir, in name order;
//! - `config.ini` and `prusaslicer.ini` are `key = value` lines, keys sorted;
//! - PrusaSlicer's SL1 and SL1S profiles say `display_orientation = portrait` with
//!   `display_pixels_x = 2560`, `display_pixels_y` 1440 (SL1) or 1620 (SL1S): a portrait raster
//!   swaps the two, so their PNGs are 1440 × 2560 and 1620 × 2560, the panels' own size (slafw:
//!   SL1 1440 × 2560 pixels of 46.875 µm; SL1S 540 × 2560 RGB pixels whose 1620 sub-pixels are the
//!   mono pixels, 50 µm), and the image is turned a quarter on the way ([`Orientation`]);
//! - thumbnails are `thumbnail/thumbnail<w>x<h>.png`, 400 × 400 and 800 × 480 (`thumbnails` key).
//!
//! Split as the `.goo` module is: the two ini files ([`config`]), a layer's PNG ([`layer`]), the
//! thumbnails ([`preview`]) and the archive written and read layer by layer ([`file`]).

pub mod config;
pub mod file;
pub mod layer;
pub mod preview;

pub use file::{Sl1Reader, Sl1Writer};

use super::{Format, FormatError, JobHeader, JobReader, JobWriter};
use std::path::Path;

/// The entry the printer reads its settings from.
pub const CONFIG_INI: &str = "config.ini";
/// The entry with the slicer's settings (display size, orientation, mirrors).
pub const PRUSASLICER_INI: &str = "prusaslicer.ini";

/// How the layer PNGs lie relative to the header's (x, y) resolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Orientation {
    /// PNG width × height = `resolution_px`; the PNG is the mask.
    Landscape,
    /// PNG width × height = `resolution_px` swapped; mask pixel (column u, row v) is PNG pixel
    /// (column `png_width - 1 - v`, row u).
    ///
    /// Why this quarter turn: PrusaSlicer's portrait raster swaps the model's x and y and then
    /// mirrors x unless `display_mirror_x` (its `Trafo`: "XY flipping implicitly does an X mirror"),
    /// and mirrors y unless `display_mirror_y` (origin top left). With the SL1S profile's mirrors
    /// (x 1, y 0) a model point lands at PNG column ∝ +y and row ∝ −x; this project's mask with
    /// `mirror_x` has column ∝ −x and row ∝ −y. One quarter turn maps the second onto the first,
    /// so a profile that copies PrusaSlicer's numbers (2560 × 1620, `mirror_x`) gets the PNGs
    /// PrusaSlicer writes. Under that turn the file's mirrors are ours crossed:
    /// `display_mirror_x = !mirror_y`, `display_mirror_y = !mirror_x`.
    Portrait,
}

impl Orientation {
    /// PNG (width, height) for a mask of `resolution` (x, y).
    pub fn png_size(self, resolution: [u32; 2]) -> (u32, u32) {
        match self {
            Orientation::Landscape => (resolution[0], resolution[1]),
            Orientation::Portrait => (resolution[1], resolution[0]),
        }
    }

    /// The orientation a file for `format` at `resolution` is written in: portrait exactly when the
    /// resolution is a Prusa panel turned, as PrusaSlicer's SL1 / SL1S profiles describe it.
    pub fn for_job(format: Format, resolution: [u32; 2]) -> Orientation {
        match prusa_panel(format) {
            Some([w, h]) if resolution == [h, w] => Orientation::Portrait,
            _ => Orientation::Landscape,
        }
    }
}

/// The panel (PNG width, height) of the Prusa printer a format is named for (slafw's exposure
/// screens: SL1 1440 × 2560; SL1S 540 RGB × 2560, three mono sub-pixels each).
pub fn prusa_panel(format: Format) -> Option<[u32; 2]> {
    match format {
        Format::Sl1 => Some([1440, 2560]),
        Format::Sl1s => Some([1620, 2560]),
        _ => None,
    }
}

/// The `printerModel` the firmware checks against its own (`SL1`, `SL1S`), or empty for a panel
/// that is not the Prusa printer's: the firmware refuses a project for another model, so a file
/// for another display must not claim one (PrusaSlicer writes it empty for other printers too).
pub fn printer_model(format: Format, resolution: [u32; 2]) -> &'static str {
    match prusa_panel(format) {
        Some([w, h]) if resolution == [w, h] || resolution == [h, w] => {
            if format == Format::Sl1s {
                "SL1S"
            } else {
                "SL1"
            }
        }
        _ => "",
    }
}

/// Whether a file's first bytes are a zip archive (a local file header).
pub(crate) fn sniff(head: &[u8]) -> bool {
    head.starts_with(b"PK\x03\x04")
}

/// A writer for `header.format` (`.sl1` or `.sl1s`) at `path`.
pub(crate) fn create(path: &Path, header: &JobHeader) -> Result<Box<dyn JobWriter>, FormatError> {
    Ok(Box::new(Sl1Writer::create(path, header)?))
}

/// Open a zip job file; `named` is the format the extension names (else `printerModel` decides).
pub(crate) fn open(path: &Path, named: Option<Format>) -> Result<Box<dyn JobReader>, FormatError> {
    Ok(Box::new(Sl1Reader::open(path, named)?))
}
