//! A layer's image data: `0x55`, run-length chunks of spec V1.2, a checksum.

use super::*;

/// Streams pixel runs into a layer's image data: `0x55`, chunks, checksum.
///
/// Consecutive runs of one value merge; runs may span rows (the image is one pixel stream).
/// Only the value chunks (00, 01, 11) are written; the decoder also reads diff chunks (10).
#[derive(Debug)]
pub struct RleEncoder {
    out: Vec<u8>,
    value: u8,
    len: u64,
    pixels: u64,
}

impl Default for RleEncoder {
    fn default() -> Self {
        Self::new()
    }
}

impl RleEncoder {
    /// An empty layer.
    pub fn new() -> Self {
        Self::with_buffer(Vec::new())
    }

    /// An empty layer writing into `buf` (cleared; its capacity is reused).
    pub(crate) fn with_buffer(mut buf: Vec<u8>) -> Self {
        buf.clear();
        buf.push(IMAGE_MAGIC);
        RleEncoder { out: buf, value: 0, len: 0, pixels: 0 }
    }

    /// Append `len` pixels of grey `value`.
    #[inline]
    pub fn run(&mut self, value: u8, len: u32) {
        if len == 0 {
            return;
        }
        if value == self.value || self.len == 0 {
            self.value = value;
            self.len += len as u64;
        } else {
            self.flush();
            self.value = value;
            self.len = len as u64;
        }
    }

    /// Pixels appended so far.
    pub fn pixels(&self) -> u64 {
        self.pixels + self.len
    }

    #[inline]
    fn flush(&mut self) {
        // Most runs are single edge pixels: one or two bytes.
        if self.len == 0 {
            return;
        }
        if self.len < 16 {
            let n = self.len as u8;
            match self.value {
                0x00 => self.out.push(n),
                0xff => self.out.push(0xc0 | n),
                v => self.out.extend_from_slice(&[0x40 | n, v]),
            }
            self.pixels += self.len;
            self.len = 0;
            return;
        }
        self.flush_long();
    }

    fn flush_long(&mut self) {
        // A chunk holds at most 28 bits of run length.
        const MAX: u64 = (1 << 28) - 1;
        while self.len > 0 {
            let n = self.len.min(MAX) as u32;
            let (tag, extra) = match self.value {
                0x00 => (0x00u8, None),
                0xff => (0xc0, None),
                v => (0x40, Some(v)),
            };
            let size = match n {
                0..=0xf => 0u8,
                0x10..=0xfff => 1,
                0x1000..=0xf_ffff => 2,
                _ => 3,
            };
            self.out.push(tag | (size << 4) | (n & 0xf) as u8);
            if let Some(v) = extra {
                self.out.push(v);
            }
            // Extra length bytes: most significant first, above the low nibble.
            for k in (0..size).rev() {
                self.out.push((n >> (4 + 8 * k as u32)) as u8);
            }
            self.pixels += n as u64;
            self.len -= n as u64;
        }
    }

    /// The finished image data (with magic and checksum).
    pub fn finish(mut self) -> Vec<u8> {
        self.flush();
        let sum = self.out[1..].iter().fold(0u8, |s, &b| s.wrapping_add(b));
        self.out.push(!sum);
        self.out
    }
}

/// Check a layer's image data for its leading 0x55 and its checksum.
pub(crate) fn check_image_data(data: &[u8]) -> Result<(), RleError> {
    if data.len() < 2 || data[0] != IMAGE_MAGIC {
        return Err(RleError::NoMagic);
    }
    let chunks = &data[1..data.len() - 1];
    let found = data[data.len() - 1];
    let expected = !chunks.iter().fold(0u8, |s, &b| s.wrapping_add(b));
    if found != expected {
        return Err(RleError::Checksum { found, expected });
    }
    Ok(())
}

/// Check a layer's image data: magic, checksum and that the runs cover exactly `pixels` pixels.
pub(crate) fn verify_image_data(data: &[u8], pixels: u64) -> Result<(), RleError> {
    let mut n = 0u64;
    decode_runs(data, |_, len| n += len as u64)?;
    if n != pixels {
        return Err(RleError::PixelCount { found: n, expected: pixels });
    }
    Ok(())
}

/// Decode a layer's image data, calling `run(value, len)` for each run in pixel order.
///
/// Checks the magic and the checksum first. Returns the number of pixels decoded.
pub fn decode_runs(data: &[u8], mut run: impl FnMut(u8, u32)) -> Result<u64, RleError> {
    check_image_data(data)?;
    let chunks = &data[1..data.len() - 1];
    let mut i = 0;
    let mut prev: u8 = 0;
    let mut total = 0u64;
    while i < chunks.len() {
        let at = i + 1;
        let b0 = chunks[i];
        i += 1;
        let mut byte = || -> Result<u8, RleError> {
            let b = *chunks.get(i).ok_or(RleError::Truncated(at))?;
            i += 1;
            Ok(b)
        };
        let (value, len) = if b0 >> 6 == 0b10 {
            let d = b0 & 0xf;
            let len = if b0 & 0x10 != 0 { byte()? as u32 } else { 1 };
            let v = if b0 & 0x20 == 0 { prev.checked_add(d) } else { prev.checked_sub(d) };
            (v.ok_or(RleError::BadChunk(at))?, len)
        } else {
            let value = match b0 >> 6 {
                0 => 0x00,
                3 => 0xff,
                _ => byte()?,
            };
            let mut len = (b0 & 0xf) as u32;
            let mut hi = 0u32;
            for _ in 0..(b0 >> 4) & 3 {
                hi = (hi << 8) | byte()? as u32;
            }
            len |= hi << 4;
            (value, len)
        };
        if len == 0 {
            return Err(RleError::BadChunk(at));
        }
        run(value, len);
        total += len as u64;
        prev = value;
    }
    Ok(total)
}
