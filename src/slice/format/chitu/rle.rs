//! Layer data: the `.ctb` 7-bit grey runs (optionally XOR-scrambled), the `.cbddlp` / `.photon`
//! 1-bit runs of each bit plane, and the grey levels both quantise to.
//!
//! Encodings as catibo `doc/cbddlp-ctb.adoc` describes them ("RLE7", "RLE1", the "86 cipher"); the
//! cipher's constant is the one that decodes Chitubox's files (0xD8A83423: catibo's `src/crypto.rs`
//! and UVtools use it; its write-up prints 0xD8A83424).

/// Longest run one 7-bit chunk holds (28 bits of length).
const RLE7_MAX_RUN: u32 = (1 << 28) - 1;
/// Longest run one 1-bit byte holds: Chitubox stops at 125 (0x7d) though 7 bits hold 127.
const RLE1_MAX_RUN: u32 = 125;

/// Why a layer's data does not decode.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum LayerDataError {
    /// A run's length bytes are cut off by the end of the data.
    #[error("the run at byte {0} of its data is cut off")]
    Truncated(usize),
    /// A run length's first byte is not one of the four length forms.
    #[error("the run at byte {0} of its data has an invalid length byte")]
    BadLength(usize),
    /// A run of no pixels.
    #[error("the run at byte {0} of its data has length 0")]
    ZeroRun(usize),
    /// The runs do not cover the display exactly.
    #[error("its data covers {found} pixels, the display has {expected}")]
    Pixels {
        /// Pixels covered.
        found: u64,
        /// Pixels the display has.
        expected: u64,
    },
}

/// The level (0..=n) a grey `g` (0..=255) is stored as, with `n` + 1 levels: the nearest one.
#[inline]
pub(super) fn level(n: u32, g: u8) -> u8 {
    ((g as u32 * n + 127) / 255) as u8
}

/// The grey (0..=255) level `k` of `n` + 1 reads back as; `level` then `grey` is `Format::stored_grey`.
#[inline]
pub(super) fn grey(n: u32, k: u8) -> u8 {
    ((k as u32 * 255 + n / 2) / n) as u8
}

/// XOR `data` with the keystream of seed `key` and layer `iv`, in place (both ways alike).
///
/// The keystream is 32-bit words taken little-endian: step `c = key·0x2D83CDAC + 0xD8A83423`,
/// first word `(iv·0x1E1530CD + 0xEC3D47CD)·c`, each next word the last plus `c` (mod 2³²).
pub(super) fn scramble(key: u32, iv: u32, data: &mut [u8]) {
    let step = key.wrapping_mul(0x2D83_CDAC).wrapping_add(0xD8A8_3423);
    let mut word = iv.wrapping_mul(0x1E15_30CD).wrapping_add(0xEC3D_47CD).wrapping_mul(step);
    for chunk in data.chunks_mut(4) {
        for (b, k) in chunk.iter_mut().zip(word.to_le_bytes()) {
            *b ^= k;
        }
        word = word.wrapping_add(step);
    }
}

/// Streams runs of 7-bit values into `.ctb` layer data (unscrambled).
#[derive(Debug, Default)]
pub(super) struct Rle7Encoder {
    out: Vec<u8>,
    value: u8,
    len: u64,
}

impl Rle7Encoder {
    /// An empty layer writing into `buf` (cleared, its capacity reused).
    pub(super) fn with_buffer(mut buf: Vec<u8>) -> Self {
        buf.clear();
        Rle7Encoder { out: buf, value: 0, len: 0 }
    }

    /// Append `len` pixels of value `v` (0..=127).
    #[inline]
    pub(super) fn run(&mut self, v: u8, len: u32) {
        if len == 0 {
            return;
        }
        if v != self.value && self.len > 0 {
            self.flush();
        }
        self.value = v;
        self.len += len as u64;
    }

    fn flush(&mut self) {
        while self.len > 0 {
            let n = self.len.min(RLE7_MAX_RUN as u64) as u32;
            if n == 1 {
                self.out.push(self.value);
            } else {
                self.out.push(self.value | 0x80);
                // Length bytes are big-endian, the only big-endian numbers in these formats.
                match n {
                    0..=0x7f => self.out.push(n as u8),
                    0x80..=0x3fff => self.out.extend_from_slice(&[0x80 | (n >> 8) as u8, n as u8]),
                    0x4000..=0x1f_ffff => {
                        self.out.extend_from_slice(&[0xc0 | (n >> 16) as u8, (n >> 8) as u8, n as u8])
                    }
                    _ => self.out.extend_from_slice(&[
                        0xe0 | (n >> 24) as u8,
                        (n >> 16) as u8,
                        (n >> 8) as u8,
                        n as u8,
                    ]),
                }
            }
            self.len -= n as u64;
        }
    }

    /// The finished layer data.
    pub(super) fn finish(mut self) -> Vec<u8> {
        self.flush();
        self.out
    }
}

/// Decode `.ctb` layer data (unscrambled), calling `run(value, len)` for each run (value 0..=127);
/// checks that the runs cover exactly `pixels`.
pub(super) fn decode_rle7(
    data: &[u8],
    pixels: u64,
    mut run: impl FnMut(u8, u32),
) -> Result<(), LayerDataError> {
    let mut i = 0;
    let mut total = 0u64;
    while i < data.len() {
        let at = i;
        let b = data[i];
        i += 1;
        let len = if b & 0x80 == 0 {
            1
        } else {
            let first = *data.get(i).ok_or(LayerDataError::Truncated(at))?;
            let extra = match first {
                0x00..=0x7f => 0,
                0x80..=0xbf => 1,
                0xc0..=0xdf => 2,
                0xe0..=0xef => 3,
                _ => return Err(LayerDataError::BadLength(at)),
            };
            let rest = data.get(i + 1..i + 1 + extra).ok_or(LayerDataError::Truncated(at))?;
            let mask = [0x7f, 0x3f, 0x1f, 0x0f][extra];
            let len = rest.iter().fold((first & mask) as u32, |l, &x| (l << 8) | x as u32);
            i += 1 + extra;
            if len == 0 {
                return Err(LayerDataError::ZeroRun(at));
            }
            len
        };
        run(b & 0x7f, len);
        total += len as u64;
    }
    if total != pixels {
        return Err(LayerDataError::Pixels { found: total, expected: pixels });
    }
    Ok(())
}

/// Streams runs of one bit into one `.cbddlp` bit plane.
#[derive(Debug, Default)]
pub(super) struct Rle1Encoder {
    out: Vec<u8>,
    bit: bool,
    len: u64,
}

impl Rle1Encoder {
    /// Append `len` pixels of `bit`.
    #[inline]
    pub(super) fn run(&mut self, bit: bool, len: u32) {
        if bit != self.bit {
            self.flush();
            self.bit = bit;
        }
        self.len += len as u64;
    }

    fn flush(&mut self) {
        let tag = if self.bit { 0x80 } else { 0 };
        while self.len > 0 {
            let n = self.len.min(RLE1_MAX_RUN as u64);
            self.out.push(tag | n as u8);
            self.len -= n;
        }
    }

    /// The finished plane, leaving the encoder empty for the next layer (its buffer's capacity kept).
    pub(super) fn take(&mut self, into: &mut Vec<u8>) {
        self.flush();
        self.bit = false;
        into.clear();
        std::mem::swap(into, &mut self.out);
    }
}

/// Pixels one bit plane covers, checking it has no empty run.
fn plane_pixels(data: &[u8]) -> Result<u64, LayerDataError> {
    let mut n = 0u64;
    for (at, &b) in data.iter().enumerate() {
        if b & 0x7f == 0 {
            return Err(LayerDataError::ZeroRun(at));
        }
        n += (b & 0x7f) as u64;
    }
    Ok(n)
}

/// Decode a layer's bit planes together, calling `run(count, len)` with the number of planes lit over
/// each run; `Err((plane, why))` names the plane that does not cover exactly `pixels`.
pub(super) fn decode_planes(
    planes: &[&[u8]],
    pixels: u64,
    mut run: impl FnMut(u8, u32),
) -> Result<(), (usize, LayerDataError)> {
    for (k, p) in planes.iter().enumerate() {
        let found = plane_pixels(p).map_err(|e| (k, e))?;
        if found != pixels {
            return Err((k, LayerDataError::Pixels { found, expected: pixels }));
        }
    }
    // Each plane's position: next byte, and what is left of the run it is in.
    let mut at = vec![0usize; planes.len()];
    let mut left = vec![0u32; planes.len()];
    let mut lit = vec![false; planes.len()];
    let mut done = 0u64;
    while done < pixels {
        for k in 0..planes.len() {
            if left[k] == 0 {
                let b = planes[k][at[k]];
                at[k] += 1;
                left[k] = (b & 0x7f) as u32;
                lit[k] = b & 0x80 != 0;
            }
        }
        let step = *left.iter().min().unwrap();
        let count = lit.iter().filter(|&&l| l).count() as u8;
        run(count, step);
        for l in &mut left {
            *l -= step;
        }
        done += step as u64;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::slice::format::Format;

    #[test]
    fn levels_read_back_as_the_formats_stored_grey() {
        for g in 0..=255u8 {
            assert_eq!(grey(127, level(127, g)), Format::Ctb.stored_grey(1, g), "grey {g}");
            for aa in [1u8, 2, 4, 8, 16] {
                let n = aa as u32;
                assert_eq!(grey(n, level(n, g)), Format::Cbddlp.stored_grey(aa, g), "aa {aa} grey {g}");
            }
        }
    }

    fn rle7(runs: &[(u8, u32)]) -> Vec<u8> {
        let mut e = Rle7Encoder::default();
        for &(v, n) in runs {
            e.run(v, n);
        }
        e.finish()
    }

    #[test]
    fn rle7_follows_catibos_examples_and_round_trips_every_length_form() {
        // catibo: 0x7F is one pixel of 127; 0xFF 0x2A is 42; 0xFF EF FF FF FF is 2^28 - 1.
        assert_eq!(rle7(&[(127, 1)]), [0x7f]);
        assert_eq!(rle7(&[(127, 42)]), [0xff, 0x2a]);
        assert_eq!(rle7(&[(127, RLE7_MAX_RUN)]), [0xff, 0xef, 0xff, 0xff, 0xff]);
        let runs =
            [(0u8, 0x7f), (5, 1), (127, 0x80), (64, 0x3fff), (0, 0x4000), (3, 0x1f_ffff), (9, 0x20_0000)];
        let d = rle7(&runs);
        let total: u64 = runs.iter().map(|r| r.1 as u64).sum();
        let mut back = Vec::new();
        decode_rle7(&d, total, |v, n| back.push((v, n))).unwrap();
        assert_eq!(back, runs);
        // A run longer than a chunk holds is split.
        let d = rle7(&[(1, RLE7_MAX_RUN + 2)]);
        let mut back = Vec::new();
        decode_rle7(&d, RLE7_MAX_RUN as u64 + 2, |v, n| back.push((v, n))).unwrap();
        assert_eq!(back, [(1, RLE7_MAX_RUN), (1, 2)]);
    }

    #[test]
    fn rle7_decoding_is_strict() {
        assert_eq!(decode_rle7(&[0xff], 1, |_, _| {}), Err(LayerDataError::Truncated(0)));
        assert_eq!(decode_rle7(&[0x01, 0xff, 0xc0, 0x01], 9, |_, _| {}), Err(LayerDataError::Truncated(1)));
        assert_eq!(decode_rle7(&[0xff, 0xf0], 9, |_, _| {}), Err(LayerDataError::BadLength(0)));
        assert_eq!(decode_rle7(&[0xff, 0x00], 9, |_, _| {}), Err(LayerDataError::ZeroRun(0)));
        assert_eq!(
            decode_rle7(&[0xff, 0x05], 6, |_, _| {}),
            Err(LayerDataError::Pixels { found: 5, expected: 6 })
        );
    }

    #[test]
    fn scrambling_twice_gives_the_data_back_and_follows_the_key_schedule() {
        let plain: Vec<u8> = (0..23u8).collect();
        let mut d = plain.clone();
        scramble(0x2ae2_8209, 7, &mut d);
        assert_ne!(d, plain);
        scramble(0x2ae2_8209, 7, &mut d);
        assert_eq!(d, plain);
        // The first keystream word for key 1, layer 0, worked by hand from the schedule.
        let step = 0x2D83_CDACu32.wrapping_add(0xD8A8_3423);
        let w0 = 0xEC3D_47CDu32.wrapping_mul(step);
        let mut z = [0u8; 5];
        scramble(1, 0, &mut z);
        assert_eq!(&z[..4], &w0.to_le_bytes());
        assert_eq!(z[4], w0.wrapping_add(step) as u8);
    }

    #[test]
    fn planes_merge_into_lit_counts() {
        let mut a = Rle1Encoder::default();
        let mut b = Rle1Encoder::default();
        // Plane a: 300 off, 10 on; plane b: 290 off, 20 on.
        a.run(false, 300);
        a.run(true, 10);
        b.run(false, 290);
        b.run(true, 20);
        let (mut pa, mut pb) = (Vec::new(), Vec::new());
        a.take(&mut pa);
        b.take(&mut pb);
        assert_eq!(pa, [125, 125, 50, 0x80 | 10]);
        let mut runs: Vec<(u8, u32)> = Vec::new();
        decode_planes(&[&pa, &pb], 310, |c, n| match runs.last_mut() {
            Some(r) if r.0 == c => r.1 += n,
            _ => runs.push((c, n)),
        })
        .unwrap();
        assert_eq!(runs, [(0, 290), (1, 10), (2, 10)]);
        let e = decode_planes(&[&pa, &pb[..2]], 310, |_, _| {}).unwrap_err();
        assert_eq!(e, (1, LayerDataError::Pixels { found: 250, expected: 310 }));
        assert_eq!(decode_planes(&[&[0x80]], 1, |_, _| {}).unwrap_err(), (0, LayerDataError::ZeroRun(0)));
    }
}
