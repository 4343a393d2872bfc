//! Elegoo `.goo` (spec V1.2): writer and reader.
//!
//! Layout: a 195 477-byte header, then per layer a 66-byte definition, a 4-byte data size and the
//! image data (`0x55`, RLE chunks, checksum), a `0d 0a` delimiter, and finally the 11-byte ending.
//! Big-endian throughout. The writer streams layers to a `.part` file and, on `finish`, rewrites the
//! header with the totals and renames the file into place, so a failed slice never leaves a
//! truncated job under the requested name.
//!
//! Split as mslicer's `goo_format` is: the header ([`header`]), a layer's definition ([`layer`]),
//! its run-length image data ([`rle`]), the preview images ([`preview`]), and the file written and read
//! layer by layer ([`file`]).

mod fields;
pub mod file;
pub mod header;
pub mod job;
pub mod layer;
pub mod preview;
pub mod rle;

pub use file::{GooReader, GooWriter};
pub use header::{GooHeader, HeaderError};
pub use layer::LayerDef;
pub use preview::{BigPreview, GooPreview, SmallPreview};
pub(crate) use rle::{check_image_data, verify_image_data};
pub use rle::{decode_runs, RleEncoder};

use crate::job::LayerSource;
use std::path::Path;

/// The format version string written and expected.
pub(crate) const VERSION: &[u8; 4] = b"V3.0";
/// The fixed magic tag after the version.
pub(crate) const MAGIC: [u8; 8] = [0x07, 0x00, 0x00, 0x00, 0x44, 0x4C, 0x50, 0x00];
/// The file's last 11 bytes.
pub(crate) const ENDING: [u8; 11] = [0x00, 0x00, 0x00, 0x07, 0x00, 0x00, 0x00, 0x44, 0x4C, 0x50, 0x00];
/// Side of the small preview, pixels.
pub(crate) const SMALL_PREVIEW: usize = 116;
/// Side of the big preview, pixels.
pub(crate) const BIG_PREVIEW: usize = 290;
/// Size of the header in bytes (where the first layer starts).
pub(crate) const HEADER_SIZE: usize = 195_477;
/// Size of one layer definition (before its data size field).
pub(crate) const LAYER_DEF_SIZE: usize = 66;
/// First byte of every layer's image data.
pub(crate) const IMAGE_MAGIC: u8 = 0x55;

/// What is wrong with a `.goo` file or layer (the formats' common error).
pub type GooError = super::FormatError;

/// A layer's image data that does not decode.
#[derive(Debug, PartialEq, Eq, thiserror::Error)]
pub enum RleError {
    /// No leading 0x55.
    #[error("image data does not start with 0x55")]
    NoMagic,
    /// Checksum mismatch.
    #[error("image data checksum is {found:#04x}, its bytes sum to {expected:#04x}")]
    Checksum {
        /// The stored checksum.
        found: u8,
        /// The checksum of the chunks.
        expected: u8,
    },
    /// A chunk runs past the end.
    #[error("chunk at byte {0} is cut off")]
    Truncated(usize),
    /// A zero-length run or a diff leaving 0..=255.
    #[error("chunk at byte {0} is invalid")]
    BadChunk(usize),
    /// The runs do not cover the image exactly.
    #[error("image data covers {found} pixels, the display has {expected}")]
    PixelCount {
        /// Pixels covered.
        found: u64,
        /// Pixels expected.
        expected: u64,
    },
}

/// Now in UTC as `YYYY-MM-DD HH:MM:SS` (the `.goo` file time).
pub(crate) fn file_time_now() -> String {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let (days, rem) = ((secs / 86_400) as i64, secs % 86_400);
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + (month <= 2) as i64;
    format!("{year:04}-{month:02}-{day:02} {:02}:{:02}:{:02}", rem / 3600, rem / 60 % 60, rem % 60)
}

/// Open a `.goo` file as a job the printer link can stream, layers read on demand.
pub fn open_job(path: &Path) -> Result<Box<dyn LayerSource>, GooError> {
    Ok(Box::new(GooReader::open(path)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode(data: &[u8]) -> Vec<(u8, u32)> {
        let mut v = Vec::new();
        decode_runs(data, |a, b| v.push((a, b))).unwrap();
        v
    }

    #[test]
    fn run_lengths_follow_the_spec_examples() {
        // The spec's first two examples: 0x3f 55 56 57 → 0x00 × 0x555657f;
        // 0x75 aa bb cc 15 → 0xaa × 0xbbcc155 (its fourth example is inconsistent, see the notes).
        let mut e = RleEncoder::new();
        e.run(0, 0x555657f);
        let d = e.finish();
        assert_eq!(&d[..5], &[0x55, 0x3f, 0x55, 0x56, 0x57]);
        assert_eq!(decode(&d), vec![(0, 0x555657f)]);
        let mut e = RleEncoder::new();
        e.run(0xaa, 0xbbcc155);
        let d = e.finish();
        assert_eq!(&d[1..d.len() - 1], &[0x75, 0xaa, 0xbb, 0xcc, 0x15]);
        let mut e = RleEncoder::new();
        e.run(0xaa, 0x155);
        e.run(0xff, 1);
        e.run(0, 5);
        let d = e.finish();
        assert_eq!(&d[1..d.len() - 1], &[0x55, 0xaa, 0x15, 0xc1, 0x05]);
        assert_eq!(decode(&d), vec![(0xaa, 0x155), (0xff, 1), (0, 5)]);
    }

    #[test]
    fn an_empty_layer_has_no_chunks() {
        let d = RleEncoder::new().finish();
        assert_eq!(d, vec![0x55, 0xff]);
        assert_eq!(decode(&d), vec![]);
    }

    #[test]
    fn decoder_reads_diff_chunks_and_rejects_bad_checksums() {
        // 0xff × 1, then diff −1 × 1, then diff −2 × 0xee (the spec's examples).
        let chunks = [0xc1u8, 0xa1, 0xb2, 0xee];
        let mut d = vec![0x55];
        d.extend_from_slice(&chunks);
        d.push(!chunks.iter().fold(0u8, |s, &b| s.wrapping_add(b)));
        assert_eq!(decode(&d), vec![(0xff, 1), (0xfe, 1), (0xfc, 0xee)]);
        let last = d.len() - 1;
        d[last] ^= 1;
        assert!(matches!(decode_runs(&d, |_, _| {}), Err(RleError::Checksum { .. })));
    }

    #[test]
    fn file_time_is_a_plausible_utc_date() {
        let t = file_time_now();
        assert_eq!(t.len(), 19, "{t}");
        let year: i32 = t[..4].parse().unwrap();
        assert!((2024..2200).contains(&year), "{t}");
        assert_eq!((&t[4..5], &t[13..14]), ("-", ":"));
    }

    #[test]
    fn a_header_claiming_too_many_layers_is_an_error_not_an_abort() {
        let h =
            GooHeader { total_layers: u32::MAX, x_resolution: 10, y_resolution: 10, ..GooHeader::default() };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("lying.goo");
        let mut bytes = h.to_bytes();
        bytes.extend_from_slice(&ENDING);
        std::fs::write(&path, bytes).unwrap();
        let e = GooReader::open(&path).err().expect("must fail").to_string();
        assert!(e.contains("lying.goo") && e.contains("layer 0"), "{e}");
    }

    #[test]
    fn header_round_trips_every_field() {
        let h = GooHeader {
            printer_name: "Elegoo Saturn 3 Ultra".into(),
            total_layers: 7,
            x_resolution: 11520,
            y_resolution: 5120,
            bottom_layers: 5,
            transition_layers: 4,
            exposure_s: 2.5,
            retract_speed: 210.0,
            small_preview: (0..SMALL_PREVIEW * SMALL_PREVIEW).map(|i| i as u16).collect(),
            ..GooHeader::default()
        };
        let b = h.to_bytes();
        assert_eq!(b.len(), HEADER_SIZE);
        assert_eq!(GooHeader::from_bytes(&b).unwrap(), h);
    }
}
