//! Chitubox `.ctb` (v3, v4), `.cbddlp` and `.photon`: the files ChiTu boards print.
//!
//! Layout (little-endian throughout): a 112-byte header of offsets and settings, two previews
//! (400 × 300 and 200 × 125, run-length RGB), the print parameters, the slicer info with the machine
//! name, (`.ctb` v4) a parameter block, the layer table (36 bytes a layer and bit plane), and the
//! layers' data. A `.ctb` layer is one image of 7-bit grey runs, XOR-scrambled under the header's
//! seed, preceded in v3/v4 by an 84-byte record of its motion and light; a `.cbddlp` / `.photon`
//! layer is one 1-bit run image per anti-aliasing level. A `.photon` stores each layer's bottom z
//! (the first 0), the others its top. Facts from catibo's write-up, mariner's readers and UVtools'
//! notes, checked against Chitubox's own files (see the submodules).
//!
//! Split as the `.goo` module is: the header records ([`header`]), a layer's records ([`layer`]),
//! its run-length data ([`rle`]), the previews ([`preview`]), and the file written and read
//! ([`file`]).

mod fields;
pub mod file;
pub mod header;
pub mod layer;
pub mod preview;
pub mod rle;

pub use file::{ChituReader, ChituWriter};
pub use header::{ChituHeader, FileHeader, ParamsV4, PreviewHeader, PrintParams, SlicerInfo};
pub use layer::{LayerDef, LayerDefEx};

use super::{EncodedLayer, Format, FormatError, JobHeader, JobReader, JobWriter, LayerEncoder};
use std::path::Path;

/// Magic of `.cbddlp` and `.photon` files.
pub const MAGIC_CBDDLP: u32 = 0x12FD_0019;
/// Magic of `.ctb` files up to v3 (Chitubox also wrote v4 under it).
pub const MAGIC_CTB: u32 = 0x12FD_0086;
/// Magic of `.ctb` v4 files as Chitubox 1.9 writes them (UVtools' changelog: "CTB v4 (318570758)").
pub const MAGIC_CTB_V4: u32 = 0x12FD_0106;
/// Magic of encrypted `.ctb` files (not read: printer-formats.md §2).
pub const MAGIC_CTB_ENCRYPTED: u32 = 0x12FD_0107;

/// Size of the fixed header.
pub(crate) const HEADER_SIZE: usize = 112;
/// Size of a preview's image header.
pub(crate) const PREVIEW_HEADER_SIZE: usize = 32;
/// Size of the print parameters.
pub(crate) const PARAMS_SIZE: usize = 60;
/// Size of the slicer info (the machine name follows it).
pub(crate) const SLICER_SIZE: usize = 76;
/// Size of the v4 parameter block.
pub(crate) const PARAMS_V4_SIZE: usize = 464;
/// Size of a layer table entry.
pub(crate) const LAYER_DEF_SIZE: usize = 36;
/// Size of a v3+ `.ctb` layer's extended record (its table entry and 48 more bytes).
pub(crate) const LAYER_DEF_EX_SIZE: usize = 84;

/// Whether a file's first bytes are a ChiTu-family header.
pub(crate) fn sniff(head: &[u8]) -> bool {
    head.len() >= 4
        && matches!(
            u32::from_le_bytes([head[0], head[1], head[2], head[3]]),
            MAGIC_CBDDLP | MAGIC_CTB | MAGIC_CTB_V4 | MAGIC_CTB_ENCRYPTED
        )
}

/// A writer for `header.format` (`.ctb`, `.cbddlp` or `.photon`) at `path`.
pub(crate) fn create(path: &Path, header: &JobHeader) -> Result<Box<dyn JobWriter>, FormatError> {
    Ok(Box::new(ChituWriter::create(path, header)?))
}

/// Open a ChiTu-family file; `named` is the format the extension names.
pub(crate) fn open(path: &Path, named: Option<Format>) -> Result<Box<dyn JobReader>, FormatError> {
    Ok(Box::new(ChituReader::open(path, named)?))
}
