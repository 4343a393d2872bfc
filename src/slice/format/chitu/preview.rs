//! The preview images: 16-bit pixels, red in bits 15–11, green 10–6, blue 4–0, and bit 5 a run flag
//! (catibo's "RLE15"): a flagged pixel is followed by a word whose low 12 bits repeat it that many
//! more times. Runs wrap from row to row.

use image::RgbImage;

/// Run flag in a pixel word.
const RUN: u16 = 0x20;
/// Most repeats one run word holds; Chitubox stops at 0xFFE.
const MAX_REPEAT: u32 = 0xffe;

/// Why a preview's data does not decode.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum PreviewError {
    /// The data ends inside a word or before a run's length word.
    #[error("its data is cut off at byte {0}")]
    Truncated(usize),
    /// The runs do not cover the image exactly.
    #[error("its data covers {found} pixels, the image is {w} × {h}")]
    Pixels {
        /// Pixels covered (counted up to the first past the image).
        found: u64,
        /// Width.
        w: u32,
        /// Height.
        h: u32,
    },
}

fn word(p: [u8; 3]) -> u16 {
    let [r, g, b] = p.map(|c| (c >> 3) as u16);
    (r << 11) | (g << 6) | b
}

fn rgb(w: u16) -> [u8; 3] {
    let five = |v: u16| -> u8 {
        let v = (v & 0x1f) as u8;
        (v << 3) | (v >> 2)
    };
    [five(w >> 11), five(w >> 6), five(w)]
}

/// The colour a pixel reads back as: each channel kept to its top 5 bits.
pub fn stored_colour(p: [u8; 3]) -> [u8; 3] {
    rgb(word(p))
}

/// `img` as preview data.
pub fn encode(img: &RgbImage) -> Vec<u8> {
    let mut out = Vec::new();
    let mut emit = |w: u16, n: u32| {
        let mut left = n;
        while left > 0 {
            let rep = left.min(MAX_REPEAT + 1);
            if rep == 1 {
                out.extend_from_slice(&w.to_le_bytes());
            } else {
                out.extend_from_slice(&(w | RUN).to_le_bytes());
                out.extend_from_slice(&(0x3000 | (rep - 1) as u16).to_le_bytes());
            }
            left -= rep;
        }
    };
    let mut run: Option<(u16, u32)> = None;
    for p in img.pixels() {
        let w = word(p.0);
        match &mut run {
            Some((v, n)) if *v == w => *n += 1,
            _ => {
                if let Some((v, n)) = run {
                    emit(v, n);
                }
                run = Some((w, 1));
            }
        }
    }
    if let Some((v, n)) = run {
        emit(v, n);
    }
    out
}

/// Most bytes `encode` makes for a `w` × `h` image (two a pixel: a run of two takes four).
pub fn max_encoded_len(w: u32, h: u32) -> u64 {
    2 * w as u64 * h as u64
}

/// Decode `w` × `h` preview data, checking that it covers the image exactly.
pub fn decode(data: &[u8], w: u32, h: u32) -> Result<RgbImage, PreviewError> {
    let pixels = w as u64 * h as u64;
    // Each 4 bytes cover at most 4096 pixels: a larger claim cannot be met (and is not allocated).
    if pixels > (data.len() as u64 / 2) * 0x1000 {
        let mut found = 0u64;
        scan(data, |_, n| found += n as u64)?;
        return Err(PreviewError::Pixels { found, w, h });
    }
    let mut buf = Vec::with_capacity(pixels as usize * 3);
    let mut found = 0u64;
    scan(data, |c, n| {
        found += n as u64;
        if found <= pixels {
            for _ in 0..n {
                buf.extend_from_slice(&c);
            }
        }
    })?;
    if found != pixels {
        return Err(PreviewError::Pixels { found, w, h });
    }
    Ok(RgbImage::from_raw(w, h, buf).expect("exactly w × h pixels"))
}

/// Walk preview data, calling `run(colour, len)` for each run.
fn scan(data: &[u8], mut run: impl FnMut([u8; 3], u32)) -> Result<(), PreviewError> {
    let mut i = 0;
    let next = |i: &mut usize| -> Result<u16, PreviewError> {
        let b = data.get(*i..*i + 2).ok_or(PreviewError::Truncated(*i))?;
        *i += 2;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    };
    while i < data.len() {
        let w = next(&mut i)?;
        let n = if w & RUN != 0 { 1 + (next(&mut i)? & 0xfff) as u32 } else { 1 };
        run(rgb(w), n);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn catibos_examples_decode() {
        // 0xFFDF is one white pixel; 0xFFFF 0x302A is 43 (one and 42 more).
        let img = decode(&[0xdf, 0xff], 1, 1).unwrap();
        assert_eq!(img.get_pixel(0, 0).0, [255, 255, 255]);
        let img = decode(&[0xff, 0xff, 0x2a, 0x30], 43, 1).unwrap();
        assert!(img.pixels().all(|p| p.0 == [255, 255, 255]));
        assert_eq!(decode(&[0xff, 0xff], 2, 1), Err(PreviewError::Truncated(2)));
        assert_eq!(
            decode(&[0xdf, 0xff, 0xdf, 0xff], 1, 1),
            Err(PreviewError::Pixels { found: 2, w: 1, h: 1 })
        );
        assert_eq!(decode(&[0xdf, 0xff], 400, 300), Err(PreviewError::Pixels { found: 1, w: 400, h: 300 }));
    }

    #[test]
    fn images_round_trip_at_5_bits_a_channel_within_the_reserved_size() {
        let img = RgbImage::from_fn(400, 300, |x, y| {
            if y < 100 {
                image::Rgb([200, 30, 90])
            } else {
                image::Rgb([(x * 7) as u8, (y * 3) as u8, (x ^ y) as u8])
            }
        });
        let d = encode(&img);
        assert!(d.len() as u64 <= max_encoded_len(400, 300));
        let back = decode(&d, 400, 300).unwrap();
        for (a, b) in img.pixels().zip(back.pixels()) {
            assert_eq!(stored_colour(a.0), b.0);
        }
        // A flat image is a handful of runs of at most 0xFFF pixels.
        let flat = RgbImage::from_pixel(200, 125, image::Rgb([0, 0, 0]));
        assert_eq!(encode(&flat).len(), 4 * 25_000usize.div_ceil(0xfff));
    }
}
