//! The `PREVIEW` section: a 224 × 168 image as stored, RGB565 little-endian (red in the top five
//! bits, as UVtools reads Anycubic's files), rows top first; version 518's `PREVIEW2` is laid out
//! alike.

use super::header::{Get, Put, SECTION_BASE};
use crate::slice::format::fit_preview;
use crate::slice::format::goo::job::{rgb565, rgb888};
use image::RgbImage;

/// Width of the preview, pixels.
pub const WIDTH: u32 = 224;
/// Height of the preview, pixels.
pub const HEIGHT: u32 = 168;
/// Bytes of the width, mark and height after the section's name and length.
pub const FIELDS: usize = 12;
/// Bytes of the whole `PREVIEW` section.
pub const SIZE: usize = SECTION_BASE + FIELDS + (WIDTH * HEIGHT * 2) as usize;

/// The whole `PREVIEW` section for `img` (scaled to 224 × 168; black without one).
///
/// The length field counts the whole section (UVtools' reading of Anycubic's files; PrusaSlicer
/// counts it without the name and length, and readers accept both). The word between width and
/// height is 42 (`*`), as both write it.
pub fn to_bytes(img: Option<&RgbImage>) -> Vec<u8> {
    let mut p = Put(Vec::with_capacity(SIZE));
    p.section("PREVIEW", SIZE);
    p.u32(WIDTH);
    p.u32(42);
    p.u32(HEIGHT);
    match img {
        Some(img) => {
            for px in fit_preview(img, WIDTH, HEIGHT).pixels() {
                p.u16(rgb565(px.0));
            }
        }
        None => p.0.resize(SIZE, 0),
    }
    p.0
}

/// Width and height a preview section at the start of `b` says it has, after checking its name.
pub fn dimensions(b: &[u8], name: &str) -> Result<(u32, u32), String> {
    let mut g = Get { b, at: 0 };
    let (found, _) = g.section();
    if found != name {
        return Err(format!("the section there is named {found:?}, not {name:?}"));
    }
    let w = g.u32();
    let _mark = g.u32();
    let h = g.u32();
    if w == 0 || h == 0 || w > 4096 || h > 4096 {
        return Err(format!("{name} says it is {w} × {h} pixels"));
    }
    Ok((w, h))
}

/// The image from a preview's pixel data (`w` × `h` RGB565 words).
pub fn image(data: &[u8], w: u32, h: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        let i = 2 * (y * w + x) as usize;
        image::Rgb(rgb888(u16::from_le_bytes([data[i], data[i + 1]])))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_preview_round_trips_through_rgb565() {
        let img = RgbImage::from_fn(WIDTH, HEIGHT, |x, y| image::Rgb([x as u8 & 0xf8, y as u8 & 0xfc, 0xf8]));
        let b = to_bytes(Some(&img));
        assert_eq!(b.len(), SIZE);
        assert_eq!(dimensions(&b, "PREVIEW").unwrap(), (224, 168));
        let back = image(&b[SECTION_BASE + FIELDS..], WIDTH, HEIGHT);
        for (a, b) in img.pixels().zip(back.pixels()) {
            assert_eq!(rgb565(a.0), rgb565(b.0));
        }
        // Red sits in the high bits of the little-endian word.
        let red = to_bytes(Some(&RgbImage::from_pixel(WIDTH, HEIGHT, image::Rgb([255, 0, 0]))));
        assert_eq!(red[SECTION_BASE + FIELDS..][..2], [0x00, 0xf8]);
    }
}
