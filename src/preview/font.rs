//! Caption text: the public-domain 8×8 bitmap font of the `font8x8` crate, drawn at integer scales.

use font8x8::legacy::{BASIC_LEGACY, LATIN_LEGACY};
use image::{Rgb, RgbImage};

/// Glyph cell size at scale 1 (the font is 8 × 8; characters advance by 8).
pub(crate) const CELL: u32 = 8;

/// The 8 rows of a character's glyph (bit 0 = leftmost pixel); `?` for characters the font lacks.
fn glyph(c: char) -> [u8; 8] {
    let code = c as usize;
    match code {
        0x20..=0x7e => BASIC_LEGACY[code],
        0xa0..=0xff => LATIN_LEGACY[code - 0xa0],
        _ => BASIC_LEGACY['?' as usize],
    }
}

/// Width in pixels of `text` drawn at `scale`.
pub(crate) fn text_width(text: &str, scale: u32) -> u32 {
    text.chars().count() as u32 * CELL * scale
}

/// Draw `text` with its top-left corner at (x, y), clipped to the image.
pub(crate) fn draw_text(img: &mut RgbImage, x: i64, y: i64, text: &str, scale: u32, colour: [u8; 3]) {
    let s = scale.max(1) as i64;
    for (k, c) in text.chars().enumerate() {
        let g = glyph(c);
        let ox = x + k as i64 * CELL as i64 * s;
        for (row, bits) in g.iter().enumerate() {
            for col in 0..8 {
                if bits >> col & 1 == 0 {
                    continue;
                }
                for dy in 0..s {
                    for dx in 0..s {
                        let (px, py) = (ox + col * s + dx, y + row as i64 * s + dy);
                        if px >= 0 && py >= 0 && (px as u32) < img.width() && (py as u32) < img.height() {
                            img.put_pixel(px as u32, py as u32, Rgb(colour));
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_marks_pixels_inside_its_box_only() {
        let mut img = RgbImage::new(100, 30);
        draw_text(&mut img, 4, 5, "Ab 1.5 mm ×", 1, [255, 255, 255]);
        let w = text_width("Ab 1.5 mm ×", 1);
        assert_eq!(w, 88);
        let mut inside = 0;
        for (x, y, p) in img.enumerate_pixels() {
            if p.0 != [0, 0, 0] {
                assert!((4..4 + w).contains(&x) && (5..13).contains(&y), "stray pixel at {x},{y}");
                inside += 1;
            }
        }
        assert!(inside > 40);
        // A space draws nothing; "A" and "b" differ.
        assert_eq!(glyph(' '), [0; 8]);
        assert_ne!(glyph('A'), glyph('b'));
        assert_ne!(glyph('×'), glyph('?'));
    }
}
