//! A layer image in the "PW0" run-length code: 16 grey levels, runs over the whole pixel stream.
//!
//! Each chunk's high nibble is the grey level (0..=15, read back as level × 17). Levels 0 and 15
//! take a second byte: the run length is the low nibble and that byte (12 bits, up to 4095); the
//! levels between hold their run length in the low nibble alone (up to 15). Facts from UVtools'
//! `AnycubicFile.cs` (`EncodePW0` / `DecodePW0`) and PrusaSlicer's `AnycubicSLA.cpp`.

/// Longest run of level 0 or 15 in one chunk.
pub const LONG_RUN: u32 = 0xfff;
/// Longest run of the levels between in one chunk.
pub const SHORT_RUN: u32 = 0xf;

/// A layer image that does not decode.
#[derive(Debug, PartialEq, Eq, thiserror::Error)]
pub enum Pw0Error {
    /// A two-byte chunk is cut off by the end of the data.
    #[error("the chunk at byte {0} of the layer data is cut off")]
    Truncated(usize),
    /// The runs go past the image.
    #[error("the run at byte {at} of the layer data ends at pixel {end}, past the image's {pixels}")]
    Overrun {
        /// The chunk's byte.
        at: usize,
        /// Pixel just past the run.
        end: u64,
        /// Pixels in the image.
        pixels: u64,
    },
    /// The runs stop short of the image.
    #[error("the layer data covers {found} pixels, the display has {expected}")]
    PixelCount {
        /// Pixels covered.
        found: u64,
        /// Pixels expected.
        expected: u64,
    },
}

/// The grey (0..=255) a level (0..=15) reads back as.
pub fn level_grey(level: u8) -> u8 {
    level * 17
}

/// The level of a grey already quantised to the format's 16 levels (`Format::stored_grey`).
pub fn grey_level(stored: u8) -> u8 {
    // 17·k = 16·k + k with k < 16, so the high nibble is k.
    stored >> 4
}

/// Streams runs of levels into PW0 layer data; runs of one level merge.
#[derive(Debug, Default)]
pub struct Pw0Encoder {
    out: Vec<u8>,
    level: u8,
    len: u64,
    pixels: u64,
    lit: u64,
}

impl Pw0Encoder {
    /// An empty image writing into `buf` (cleared; its capacity is reused).
    pub fn with_buffer(mut buf: Vec<u8>) -> Self {
        buf.clear();
        Pw0Encoder { out: buf, ..Pw0Encoder::default() }
    }

    /// Append `len` pixels of `level` (0..=15).
    pub fn run(&mut self, level: u8, len: u32) {
        debug_assert!(level < 16);
        if len == 0 {
            return;
        }
        if level != self.level && self.len > 0 {
            self.flush();
        }
        self.level = level;
        self.len += len as u64;
    }

    fn flush(&mut self) {
        let (level, mut left) = (self.level, self.len);
        self.pixels += left;
        if level != 0 {
            self.lit += left;
        }
        while left > 0 {
            if level == 0 || level == 15 {
                let n = left.min(LONG_RUN as u64) as u16;
                self.out.extend_from_slice(&((level as u16) << 12 | n).to_be_bytes());
                left -= n as u64;
            } else {
                let n = left.min(SHORT_RUN as u64) as u8;
                self.out.push(level << 4 | n);
                left -= n as u64;
            }
        }
        self.len = 0;
    }

    /// Pixels appended so far.
    pub fn pixels(&self) -> u64 {
        self.pixels + self.len
    }

    /// The finished data and the number of lit (non-zero) pixels.
    pub fn finish(mut self) -> (Vec<u8>, u64) {
        self.flush();
        (self.out, self.lit)
    }
}

/// Decode PW0 data of an image of `pixels` pixels, calling `run(grey, len)` per chunk in pixel order
/// (grey on the 0..=255 scale); every pixel must be covered exactly once.
pub fn decode_runs(data: &[u8], pixels: u64, mut run: impl FnMut(u8, u32)) -> Result<(), Pw0Error> {
    let mut i = 0;
    let mut done = 0u64;
    while i < data.len() {
        let at = i;
        let b = data[i];
        let level = b >> 4;
        let len = if level == 0 || level == 15 {
            let lo = *data.get(i + 1).ok_or(Pw0Error::Truncated(at))?;
            i += 2;
            ((b & 0xf) as u32) << 8 | lo as u32
        } else {
            i += 1;
            (b & 0xf) as u32
        };
        let end = done + len as u64;
        if end > pixels {
            return Err(Pw0Error::Overrun { at, end, pixels });
        }
        if len > 0 {
            run(level_grey(level), len);
        }
        done = end;
    }
    if done != pixels {
        return Err(Pw0Error::PixelCount { found: done, expected: pixels });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode(d: &[u8], pixels: u64) -> Vec<(u8, u32)> {
        let mut v: Vec<(u8, u32)> = Vec::new();
        decode_runs(d, pixels, |g, n| match v.last_mut() {
            Some(last) if last.0 == g => last.1 += n,
            _ => v.push((g, n)),
        })
        .unwrap();
        v
    }

    #[test]
    fn long_levels_take_two_bytes_and_the_others_one() {
        let mut e = Pw0Encoder::default();
        e.run(0, 5000);
        e.run(15, 3);
        e.run(7, 20);
        e.run(0, 1);
        let (d, lit) = e.finish();
        assert_eq!(d, vec![0x0f, 0xff, 0x03, 0x89, 0xf0, 0x03, 0x7f, 0x75, 0x00, 0x01]);
        assert_eq!(lit, 23);
        assert_eq!(decode(&d, 5024), vec![(0, 5000), (255, 3), (119, 20), (0, 1)]);
    }

    #[test]
    fn the_decoder_is_strict_about_the_image_size_and_cut_chunks() {
        let mut e = Pw0Encoder::default();
        e.run(0, 100);
        let (d, _) = e.finish();
        assert_eq!(decode_runs(&d, 99, |_, _| {}), Err(Pw0Error::Overrun { at: 0, end: 100, pixels: 99 }));
        assert_eq!(decode_runs(&d, 101, |_, _| {}), Err(Pw0Error::PixelCount { found: 100, expected: 101 }));
        assert_eq!(decode_runs(&d[..1], 100, |_, _| {}), Err(Pw0Error::Truncated(0)));
    }

    #[test]
    fn levels_map_to_the_formats_stored_grey() {
        use crate::slice::format::Format;
        for g in 0..=255u8 {
            let s = Format::Pwmx.stored_grey(16, g);
            assert_eq!(level_grey(grey_level(s)), s, "grey {g}");
        }
    }
}
