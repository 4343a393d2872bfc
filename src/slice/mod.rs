//! Resin slicing: sections, anti-aliased rasteriser, printer file formats, printer profiles.
//!
//! Owner: slicer work (issue 3).

pub mod format;
