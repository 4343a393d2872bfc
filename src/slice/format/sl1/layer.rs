//! One layer as an 8-bit grey PNG: encoded from the `.goo` runs, decoded back to them.
//!
//! A landscape layer is written run by run ([`RunPng`]) and read row by row (the `png` crate's row
//! reader), so no bitmap is held; a portrait layer is a quarter turn of the mask, which needs the
//! whole image once (one layer: 4 MB on the SL1S).

use super::Orientation;
use crate::slice::format::goo::{decode_runs, RleEncoder, RleError};
use crate::slice::format::png::RunPng;
use std::io::{BufRead, BufReader, Read, Seek, SeekFrom, Write};

/// Why a layer could not be encoded or decoded.
#[derive(Debug, thiserror::Error)]
pub enum LayerPngError {
    /// The mask's image data is corrupt or does not fill the display.
    #[error("{0}")]
    Mask(#[from] RleError),
    /// The PNG encoder failed (or the archive under it).
    #[error("{0}")]
    Encode(#[from] png::EncodingError),
    /// The PNG does not decode.
    #[error("{0}")]
    Decode(#[from] png::DecodingError),
    /// The PNG is not the display's size.
    #[error("the PNG is {found:?} pixels, the display {expected:?}")]
    Size {
        /// Its (width, height).
        found: (u32, u32),
        /// The display's (width, height) in the file's orientation.
        expected: (u32, u32),
    },
    /// The PNG is not 8-bit grey.
    #[error("the PNG is {color:?} at {depth:?} bits, not 8-bit grey")]
    NotGrey {
        /// Its colour type.
        color: png::ColorType,
        /// Its bit depth.
        depth: png::BitDepth,
    },
}

/// What a written layer held: the sum of its grey values (255 a fully lit pixel).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Written {
    /// Σ grey over the layer.
    pub grey_sum: u64,
}

/// Write `mask` (`.goo` image data of a `resolution` (x, y) display) as a PNG to `out`.
pub fn write_png<W: Write>(
    out: W,
    resolution: [u32; 2],
    orientation: Orientation,
    mask: &[u8],
) -> Result<Written, LayerPngError> {
    let [w, h] = resolution;
    let (pw, ph) = orientation.png_size(resolution);
    let mut png = RunPng::new(pw, ph);
    let mut grey_sum = 0u64;
    let expected = w as u64 * h as u64;
    let pixels = match orientation {
        Orientation::Landscape => decode_runs(mask, |value, len| {
            grey_sum += value as u64 * len as u64;
            png.run(value, len as u64);
        })?,
        Orientation::Portrait => {
            let mut image = Vec::with_capacity(expected as usize);
            let pixels = decode_runs(mask, |value, len| {
                grey_sum += value as u64 * len as u64;
                // Never past the display: a mask with too many pixels is refused below.
                let room = (expected as usize).saturating_sub(image.len());
                image.resize(image.len() + (len as usize).min(room), value);
            })?;
            if pixels == expected {
                // PNG row r is mask column r, read from the mask's last row up (see `Orientation`).
                for r in 0..ph as usize {
                    for c in 0..pw as usize {
                        png.run(image[(pw as usize - 1 - c) * w as usize + r], 1);
                    }
                }
            }
            pixels
        }
    };
    if pixels != expected {
        return Err(RleError::PixelCount { found: pixels, expected }.into());
    }
    png.finish(out).map_err(png::EncodingError::IoError)?;
    Ok(Written { grey_sum })
}

/// Appends one row's pixels to `enc` as runs.
fn push_row(enc: &mut RleEncoder, row: &[u8]) {
    let mut i = 0;
    while i < row.len() {
        let v = row[i];
        let start = i;
        while i < row.len() && row[i] == v {
            i += 1;
        }
        enc.run(v, (i - start) as u32);
    }
}

/// A reader the `png` decoder takes: it requires `Seek` of its input but reads it front to back,
/// and a zip entry is a deflate stream that cannot seek. Seeking forward skips; back is refused.
struct Forward<R> {
    inner: BufReader<R>,
    at: u64,
}

impl<R: Read> Read for Forward<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.at += n as u64;
        Ok(n)
    }
}

impl<R: Read> BufRead for Forward<R> {
    fn fill_buf(&mut self) -> std::io::Result<&[u8]> {
        self.inner.fill_buf()
    }

    fn consume(&mut self, n: usize) {
        self.inner.consume(n);
        self.at += n as u64;
    }
}

impl<R: Read> Seek for Forward<R> {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        let target = match pos {
            SeekFrom::Start(p) => Some(p),
            SeekFrom::Current(d) => self.at.checked_add_signed(d),
            SeekFrom::End(_) => None,
        };
        match target {
            Some(t) if t >= self.at => {
                let skip = t - self.at;
                std::io::copy(&mut (&mut *self).take(skip), &mut std::io::sink())?;
                if self.at != t {
                    return Err(std::io::ErrorKind::UnexpectedEof.into());
                }
                Ok(t)
            }
            _ => Err(std::io::Error::new(std::io::ErrorKind::Unsupported, "a zip entry cannot seek back")),
        }
    }
}

/// Read a layer PNG of a `resolution` (x, y) display back to `.goo` image data; it must be 8-bit
/// grey and exactly the display's size in `orientation`.
pub fn read_png<R: Read>(
    input: R,
    resolution: [u32; 2],
    orientation: Orientation,
) -> Result<Vec<u8>, LayerPngError> {
    let expected = orientation.png_size(resolution);
    let mut dec = png::Decoder::new_with_limits(
        Forward { inner: BufReader::with_capacity(1 << 16, input), at: 0 },
        png::Limits { bytes: (expected.0 as usize * expected.1 as usize).saturating_mul(2).max(1 << 20) },
    );
    // The stored values exactly: no expansion, no gamma, no stripping.
    dec.set_transformations(png::Transformations::IDENTITY);
    let mut reader = dec.read_info()?;
    let info = reader.info();
    let found = (info.width, info.height);
    if found != expected {
        return Err(LayerPngError::Size { found, expected });
    }
    if info.color_type != png::ColorType::Grayscale || info.bit_depth != png::BitDepth::Eight {
        return Err(LayerPngError::NotGrey { color: info.color_type, depth: info.bit_depth });
    }
    let mut enc = RleEncoder::new();
    let (pw, ph) = found;
    if orientation == Orientation::Landscape && !info.interlaced {
        while let Some(row) = reader.next_row()? {
            push_row(&mut enc, row.data());
        }
    } else {
        let mut image = vec![0u8; pw as usize * ph as usize];
        reader.next_frame(&mut image)?;
        match orientation {
            Orientation::Landscape => push_row(&mut enc, &image),
            Orientation::Portrait => {
                let mut row = vec![0u8; resolution[0] as usize];
                // Mask row v is PNG column pw − 1 − v, read top down (the inverse of `write_png`).
                for v in 0..resolution[1] as usize {
                    let c = pw as usize - 1 - v;
                    for (u, px) in row.iter_mut().enumerate() {
                        *px = image[u * pw as usize + c];
                    }
                    push_row(&mut enc, &row);
                }
            }
        }
    }
    Ok(enc.finish())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::slice::format::mask_runs;

    /// A 5 × 3 mask whose pixel (u, v) is 10 v + u (every pixel distinct), as image data.
    fn mask() -> Vec<u8> {
        let mut e = RleEncoder::new();
        for v in 0..3u8 {
            for u in 0..5u8 {
                e.run(10 * v + u, 1);
            }
        }
        e.finish()
    }

    fn png_pixels(bytes: &[u8]) -> ((u32, u32), Vec<u8>) {
        let img = image::load_from_memory(bytes).unwrap();
        assert!(matches!(img, image::DynamicImage::ImageLuma8(_)), "8-bit grey");
        let img = img.to_luma8();
        (img.dimensions(), img.into_raw())
    }

    #[test]
    fn landscape_is_the_mask_row_by_row() {
        let mut out = Vec::new();
        let w = write_png(&mut out, [5, 3], Orientation::Landscape, &mask()).unwrap();
        assert_eq!(w.grey_sum, (0..3).map(|v| (0..5).map(|u| 10 * v + u).sum::<u64>()).sum::<u64>());
        let (size, px) = png_pixels(&out);
        assert_eq!(size, (5, 3));
        assert_eq!(px, (0..3).flat_map(|v| (0..5).map(move |u| 10 * v + u)).collect::<Vec<u8>>());
        let back = read_png(&out[..], [5, 3], Orientation::Landscape).unwrap();
        assert_eq!(mask_runs(&back).unwrap(), mask_runs(&mask()).unwrap());
    }

    #[test]
    fn portrait_is_a_quarter_turn_and_back() {
        let mut out = Vec::new();
        write_png(&mut out, [5, 3], Orientation::Portrait, &mask()).unwrap();
        let (size, px) = png_pixels(&out);
        assert_eq!(size, (3, 5));
        // PNG (column c, row r) = mask (column r, row 2 − c): mask row 0 is the PNG's last column.
        for r in 0..5u8 {
            for c in 0..3u8 {
                assert_eq!(px[r as usize * 3 + c as usize], 10 * (2 - c) + r, "PNG ({c}, {r})");
            }
        }
        let back = read_png(&out[..], [5, 3], Orientation::Portrait).unwrap();
        assert_eq!(mask_runs(&back).unwrap(), mask_runs(&mask()).unwrap());
    }

    #[test]
    fn a_png_of_another_size_or_colour_is_refused() {
        let mut out = Vec::new();
        write_png(&mut out, [5, 3], Orientation::Landscape, &mask()).unwrap();
        assert!(matches!(
            read_png(&out[..], [5, 3], Orientation::Portrait),
            Err(LayerPngError::Size { found: (5, 3), expected: (3, 5) })
        ));
        let mut rgb = Vec::new();
        image::RgbImage::new(5, 3)
            .write_to(&mut std::io::Cursor::new(&mut rgb), image::ImageFormat::Png)
            .unwrap();
        let e = read_png(&rgb[..], [5, 3], Orientation::Landscape).unwrap_err();
        assert!(matches!(e, LayerPngError::NotGrey { color: png::ColorType::Rgb, .. }), "{e}");
        for o in [Orientation::Landscape, Orientation::Portrait] {
            let mut short = RleEncoder::new();
            short.run(0, 14);
            let e = write_png(Vec::new(), [5, 3], o, &short.finish()).unwrap_err();
            assert!(
                matches!(e, LayerPngError::Mask(RleError::PixelCount { found: 14, expected: 15 })),
                "{e}"
            );
        }
    }
}
