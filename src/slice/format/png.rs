//! 8-bit grey PNGs written straight from a mask's runs, and one layer as a PNG for inspection.
//!
//! A 12K layer is 59 M pixels of a few hundred runs; deflating its bytes costs ~60 ms a layer with
//! the fastest general encoder, 3 minutes a job. [`RunPng`] instead codes each run as one literal and
//! distance-1 copies (RFC 1951), under a fixed Huffman table in which a 258-byte copy of the last byte
//! is two zero bits, and sums the zlib Adler-32 per run in closed form: the cost is the runs', not
//! the pixels'. Unfiltered rows (filter byte 0) let a background run continue across rows.

use super::goo::{decode_runs, RleError};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// Lengths a deflate copy can have, and the codes (257 + index) whose bases these are.
const LENGTH_BASE: [u16; 29] = [
    3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 15, 17, 19, 23, 27, 31, 35, 43, 51, 59, 67, 83, 99, 115, 131, 163, 195,
    227, 258,
];
/// Extra bits after each length code.
const LENGTH_EXTRA: [u8; 29] =
    [0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3, 4, 4, 4, 4, 5, 5, 5, 5, 0];
/// The order code-length code lengths are sent in (RFC 1951 §3.2.7).
const CL_ORDER: [usize; 19] = [16, 17, 18, 0, 8, 7, 9, 6, 10, 5, 11, 4, 12, 3, 13, 2, 14, 1, 15];
/// The Adler-32 modulus.
const ADLER: u64 = 65521;
/// Longest copy.
const MAX_COPY: u64 = 258;

/// Code lengths of the literal/length alphabet: the 258-byte copy (code 285) takes one bit, the
/// rarer literals and the end of block ten, the rest nine — a complete code (Σ 2^-len = 1).
fn litlen_lengths() -> [u8; 286] {
    let mut l = [9u8; 286];
    for s in (198..=254).chain([256]) {
        l[s] = 10;
    }
    l[285] = 1;
    l
}

/// Canonical Huffman codes for `lengths` (RFC 1951 §3.2.2), bit-reversed for the LSB-first stream.
fn canonical_codes(lengths: &[u8]) -> Vec<u16> {
    let mut count = [0u16; 16];
    for &l in lengths {
        count[l as usize] += 1;
    }
    count[0] = 0;
    let mut next = [0u16; 16];
    let mut code = 0u16;
    for bits in 1..16 {
        code = (code + count[bits - 1]) << 1;
        next[bits] = code;
    }
    lengths
        .iter()
        .map(|&l| {
            if l == 0 {
                return 0;
            }
            let c = next[l as usize];
            next[l as usize] += 1;
            c.reverse_bits() >> (16 - l)
        })
        .collect()
}

/// A zlib stream of byte runs: one dynamic-Huffman deflate block, coded as runs arrive.
struct RunDeflate {
    out: Vec<u8>,
    bits: u64,
    nbits: u32,
    /// The byte of the run not yet coded (a following run of the same byte extends it)…
    pending_v: u8,
    /// …and its length (0: none).
    pending_n: u64,
    litlen: [(u16, u8); 286],
    /// For each copy length 3..=258 (index len − 3): its length code, extra bits and distance code
    /// as one bit string, and that string's length.
    copies: Vec<(u32, u32)>,
    adler_a: u64,
    adler_b: u64,
}

impl RunDeflate {
    fn new() -> RunDeflate {
        let lengths = litlen_lengths();
        let codes = canonical_codes(&lengths);
        let mut litlen = [(0u16, 0u8); 286];
        for (s, e) in litlen.iter_mut().enumerate() {
            *e = (codes[s], lengths[s]);
        }
        let copies = (3..=MAX_COPY)
            .map(|len| {
                let i = LENGTH_BASE.partition_point(|&b| b as u64 <= len) - 1;
                let (code, n) = litlen[257 + i];
                let extra = LENGTH_EXTRA[i] as u32;
                // Then distance code 0 (distance 1): a zero bit.
                let bits = code as u32 | ((len - LENGTH_BASE[i] as u64) as u32) << n;
                (bits, n as u32 + extra + 1)
            })
            .collect();
        let mut d = RunDeflate {
            out: Vec::new(),
            bits: 0,
            nbits: 0,
            pending_v: 0,
            pending_n: 0,
            litlen,
            copies,
            adler_a: 1,
            adler_b: 0,
        };
        d.out.reserve(64 << 10);
        // zlib header: deflate, 32 KiB window, no dictionary; (0x78 · 256 + 0x01) is a multiple of 31.
        d.out.extend_from_slice(&[0x78, 0x01]);
        d.put(1, 1); // BFINAL
        d.put(2, 2); // BTYPE: dynamic Huffman
        d.put(286 - 257, 5); // HLIT
        d.put(2 - 1, 5); // HDIST: distance codes 0 and 1, one bit each (only 0 is used)
                         // The code-length code: 9 → "0", 1 → "10", 10 → "11" (canonical, complete).
        let mut cl = [0u8; 19];
        cl[9] = 1;
        cl[1] = 2;
        cl[10] = 2;
        let cl_codes = canonical_codes(&cl);
        let sent = CL_ORDER.iter().rposition(|&s| cl[s] != 0).unwrap() + 1;
        d.put(sent as u64 - 4, 4); // HCLEN
        for &s in &CL_ORDER[..sent] {
            d.put(cl[s] as u64, 3);
        }
        for &l in lengths.iter().chain(&[1u8, 1]) {
            d.put(cl_codes[l as usize] as u64, cl[l as usize] as u32);
        }
        d
    }

    /// Append `nbits` low bits of `value` to the stream.
    #[inline(always)]
    fn put(&mut self, value: u64, nbits: u32) {
        self.bits |= value << self.nbits;
        self.nbits += nbits;
        if self.nbits >= 32 {
            self.out.extend_from_slice(&(self.bits as u32).to_le_bytes());
            self.bits >>= 32;
            self.nbits -= 32;
        }
    }

    /// Append `n` zero bits: what `n / 2` 258-byte copies at distance 1 code as.
    fn zeros(&mut self, mut n: u64) {
        // Up to the next byte boundary in one put.
        let to_byte = ((8 - self.nbits % 8) % 8) as u64;
        let k = to_byte.min(n);
        self.put(0, k as u32);
        n -= k;
        if n == 0 {
            return;
        }
        // On a byte boundary: pending bits go out whole, then the zeros as bytes.
        while self.nbits >= 8 {
            self.out.push(self.bits as u8);
            self.bits >>= 8;
            self.nbits -= 8;
        }
        self.out.resize(self.out.len() + (n / 8) as usize, 0);
        self.put(0, (n % 8) as u32);
    }

    #[inline(always)]
    fn symbol(&mut self, s: usize) {
        let (code, len) = self.litlen[s];
        self.put(code as u64, len as u32);
    }

    /// A copy of the previous byte, `len` (3..=258) times.
    fn copy(&mut self, len: u64) {
        let (bits, n) = self.copies[len as usize - 3];
        self.put(bits as u64, n);
    }

    #[inline]
    fn run(&mut self, value: u8, len: u64) {
        if value == self.pending_v {
            self.pending_n += len;
            return;
        }
        if self.pending_n == 1 {
            // Most runs of a layer are one edge pixel: a literal, inline.
            let v = self.pending_v;
            self.adler_a += v as u64;
            self.adler_b += self.adler_a;
            self.adler_reduce();
            self.symbol(v as usize);
        } else {
            self.code_pending();
        }
        self.pending_v = value;
        self.pending_n = len;
    }

    /// Code the pending run: its first byte as a literal, the rest as copies of it.
    fn code_pending(&mut self) {
        let (v, n) = (self.pending_v, std::mem::take(&mut self.pending_n));
        if n == 0 {
            return;
        }
        self.adler_run(v, n);
        self.symbol(v as usize);
        let mut rest = n - 1;
        // Whole 258-byte copies, leaving 0 or ≥ 3 for the tail.
        let mut whole = rest / MAX_COPY;
        if whole > 0 && rest % MAX_COPY != 0 && rest % MAX_COPY < 3 {
            whole -= 1;
        }
        debug_assert_eq!(self.litlen[285], (0, 1));
        if whole > 0 {
            self.zeros(2 * whole);
        }
        rest -= whole * MAX_COPY;
        // Now 0..=2 (a short run) or 3..=260.
        if rest > MAX_COPY {
            self.copy(rest - 3);
            rest = 3;
        }
        if rest >= 3 {
            self.copy(rest);
            rest = 0;
        }
        for _ in 0..rest {
            self.symbol(v as usize);
        }
    }

    /// Adds `n` bytes of `v` to the Adler-32: a += n v, b += n a + v n (n + 1) / 2 (mod 65521).
    ///
    /// The sums are kept unreduced while they are small (below 2^36 and 2^62), so the common short
    /// run costs no division; they are reduced before they could overflow.
    fn adler_run(&mut self, v: u8, n: u64) {
        let v = v as u64;
        if n < 1 << 20 {
            // n a < 2^56, v n (n + 1) / 2 < 2^48: b stays below 2^63.
            self.adler_b += n * self.adler_a + v * (n * (n + 1) / 2);
            self.adler_a += n * v;
            self.adler_reduce();
            return;
        }
        let (a, b) = (self.adler_a % ADLER, self.adler_b % ADLER);
        // n (n + 1) / 2 mod 65521, halving whichever factor is even so nothing overflows.
        let (p, q) = if n % 2 == 0 { (n / 2, n + 1) } else { (n, n.div_ceil(2)) };
        let tri = (p % ADLER) * (q % ADLER) % ADLER;
        self.adler_b = (b + (n % ADLER) * a + v * tri) % ADLER;
        self.adler_a = (a + (n % ADLER) * v) % ADLER;
    }

    /// Reduces the Adler-32 sums before they could overflow (a below 2^36, b below 2^62).
    #[inline(always)]
    fn adler_reduce(&mut self) {
        if self.adler_a >= 1 << 36 || self.adler_b >= 1 << 62 {
            self.adler_a %= ADLER;
            self.adler_b %= ADLER;
        }
    }

    /// The finished zlib stream.
    fn finish(mut self) -> Vec<u8> {
        self.code_pending();
        self.symbol(256);
        self.put(0, (8 - self.nbits % 8) % 8);
        while self.nbits > 0 {
            self.out.push(self.bits as u8);
            self.bits >>= 8;
            self.nbits -= 8;
        }
        let adler = (((self.adler_b % ADLER) << 16) | (self.adler_a % ADLER)) as u32;
        self.out.extend_from_slice(&adler.to_be_bytes());
        self.out
    }
}

/// An 8-bit grey PNG built from runs of pixels in row order; cost per run, not per pixel.
pub struct RunPng {
    width: u32,
    height: u32,
    deflate: RunDeflate,
    column: u32,
    rows: u32,
}

impl RunPng {
    /// An empty `width` × `height` image.
    pub fn new(width: u32, height: u32) -> RunPng {
        RunPng { width, height, deflate: RunDeflate::new(), column: 0, rows: 0 }
    }

    /// The next `len` pixels of grey `value`, wrapping across rows; pixels past the image are dropped.
    #[inline(always)]
    pub fn run(&mut self, value: u8, len: u64) {
        // Most runs lie inside a row, after its start.
        if self.column != 0 && len < (self.width - self.column) as u64 {
            self.deflate.run(value, len);
            self.column += len as u32;
        } else {
            self.run_across_rows(value, len);
        }
    }

    /// [`run`](RunPng::run) where the run starts a row, ends one or goes past it.
    fn run_across_rows(&mut self, value: u8, mut len: u64) {
        while len > 0 && self.rows < self.height {
            if self.column == 0 {
                self.deflate.run(0, 1); // filter type None
            }
            let n = len.min((self.width - self.column) as u64);
            self.deflate.run(value, n);
            self.column += n as u32;
            len -= n;
            if self.column == self.width {
                self.column = 0;
                self.rows += 1;
            }
        }
    }

    /// Pixels given so far (at most the image's).
    pub fn pixels(&self) -> u64 {
        self.rows as u64 * self.width as u64 + self.column as u64
    }

    /// Write the PNG (signature, header, one data chunk, end) to `out`; missing pixels are an error.
    pub fn finish<W: Write>(self, mut out: W) -> std::io::Result<()> {
        let expected = self.width as u64 * self.height as u64;
        if self.pixels() != expected || self.width == 0 {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("{} of the image's {expected} pixels given", self.pixels()),
            ));
        }
        out.write_all(&[0x89, b'P', b'N', b'G', b'\r', b'\n', 0x1a, b'\n'])?;
        let mut ihdr = Vec::with_capacity(13);
        ihdr.extend_from_slice(&self.width.to_be_bytes());
        ihdr.extend_from_slice(&self.height.to_be_bytes());
        // 8-bit, greyscale, deflate, adaptive filtering (each row says None), not interlaced.
        ihdr.extend_from_slice(&[8, 0, 0, 0, 0]);
        chunk(&mut out, b"IHDR", &ihdr)?;
        chunk(&mut out, b"IDAT", &self.deflate.finish())?;
        chunk(&mut out, b"IEND", &[])
    }
}

fn chunk<W: Write>(out: &mut W, kind: &[u8; 4], data: &[u8]) -> std::io::Result<()> {
    let len = u32::try_from(data.len()).map_err(|_| std::io::Error::other("PNG chunk over 4 GiB"))?;
    out.write_all(&len.to_be_bytes())?;
    out.write_all(kind)?;
    out.write_all(data)?;
    let mut crc = crc32fast::Hasher::new();
    crc.update(kind);
    crc.update(data);
    out.write_all(&crc.finalize().to_be_bytes())
}

/// Why a layer image could not be written.
#[derive(Debug, thiserror::Error)]
pub enum LayerPngError {
    /// Creating or writing the file failed.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        error: std::io::Error,
    },
    /// The layer's image data is corrupt or does not fill the image.
    #[error("{path}: {error}")]
    Data {
        /// The file.
        path: PathBuf,
        /// What is wrong with the data.
        error: RleError,
    },
}

/// Write a layer's `.goo` image data (`0x55`, chunks, checksum) as a `width` × `height` grey PNG.
pub fn write_layer_png(path: &Path, width: u32, height: u32, image_data: &[u8]) -> Result<(), LayerPngError> {
    let data = |error| LayerPngError::Data { path: path.to_path_buf(), error };
    let mut png = RunPng::new(width, height);
    let pixels = decode_runs(image_data, |value, len| png.run(value, len as u64)).map_err(data)?;
    let expected = width as u64 * height as u64;
    if pixels != expected {
        return Err(data(RleError::PixelCount { found: pixels, expected }));
    }
    let io = |error| LayerPngError::Io { path: path.to_path_buf(), error };
    let file = File::create(path).map_err(io)?;
    let mut out = BufWriter::with_capacity(1 << 16, file);
    png.finish(&mut out).map_err(io)?;
    out.flush().map_err(io)
}
#[cfg(test)]
mod tests {
    use super::*;
    use crate::slice::format::goo::RleEncoder;

    /// Pixels of `runs` laid out in row order.
    fn pixels_of(runs: &[(u8, u64)]) -> Vec<u8> {
        runs.iter().flat_map(|&(v, n)| std::iter::repeat_n(v, n as usize)).collect()
    }

    fn encoded(width: u32, height: u32, runs: &[(u8, u64)]) -> Vec<u8> {
        let mut png = RunPng::new(width, height);
        for &(v, n) in runs {
            png.run(v, n);
        }
        let mut out = Vec::new();
        png.finish(&mut out).unwrap();
        out
    }

    /// Runs of every length form a copy can take (1, 2, 3, 257–261, several whole copies and
    /// tails), in every grey the code gives 9 or 10 bits, across row ends.
    fn awkward_runs(pixels: u64) -> Vec<(u8, u64)> {
        let lengths = [1u64, 2, 3, 4, 10, 11, 130, 227, 257, 258, 259, 260, 261, 516, 517, 518, 2000, 70000];
        let (mut runs, mut total, mut k) = (Vec::new(), 0u64, 0usize);
        while total < pixels {
            let n = lengths[k % lengths.len()].min(pixels - total);
            runs.push(((k * 37 % 256) as u8, n));
            total += n;
            k += 1;
        }
        runs
    }

    #[test]
    fn the_png_crate_decodes_every_run_length_to_the_pixels() {
        for (w, h) in [(1u32, 1u32), (7, 3), (300, 200), (1021, 97)] {
            let runs = awkward_runs(w as u64 * h as u64);
            let img = image::load_from_memory(&encoded(w, h, &runs)).unwrap();
            assert!(matches!(img, image::DynamicImage::ImageLuma8(_)), "8-bit grey");
            let img = img.to_luma8();
            assert_eq!(img.dimensions(), (w, h));
            assert!(img.as_raw() == &pixels_of(&runs), "{w} × {h}");
        }
    }

    #[test]
    fn zlib_itself_inflates_the_data_and_checks_its_adler32() {
        // Python's zlib module is the reference inflater, strict about incomplete Huffman codes and
        // the checksum; the `png` crate's decoder is more lenient.
        let have = std::process::Command::new("python3").args(["-c", "import zlib"]).status();
        if !have.map(|s| s.success()).unwrap_or(false) {
            eprintln!("skipped: no python3 with zlib here");
            return;
        }
        // Short runs of every form, and runs of tens of millions of bytes (the Adler-32 sums' closed
        // form on long runs: a dark 12K layer's background is one 59 M-byte run).
        let big = [(0u8, 4_000_000u64), (255, 3), (0, 20_000_000), (7, 1), (200, 5_999_996)];
        for (w, h, runs) in [(1021u32, 97u32, awkward_runs(1021 * 97)), (6000, 5000, big.to_vec())] {
            let png = encoded(w, h, &runs);
            // The IDAT chunk follows the 8-byte signature and the 25-byte IHDR chunk.
            let len = u32::from_be_bytes(png[33..37].try_into().unwrap()) as usize;
            assert_eq!(&png[37..41], b"IDAT");
            let dir = tempfile::tempdir().unwrap();
            let (z, raw) = (dir.path().join("z"), dir.path().join("raw"));
            std::fs::write(&z, &png[41..41 + len]).unwrap();
            let script =
                "import sys, zlib; open(sys.argv[2], 'wb').write(zlib.decompress(open(sys.argv[1], 'rb').read()))";
            let st = std::process::Command::new("python3")
                .args(["-c", script])
                .arg(&z)
                .arg(&raw)
                .status()
                .unwrap();
            assert!(st.success(), "zlib refused the stream of the {w} × {h} image");
            let pixels = pixels_of(&runs);
            let expected: Vec<u8> = pixels
                .chunks(w as usize)
                .flat_map(|row| std::iter::once(0).chain(row.iter().copied()))
                .collect();
            assert!(std::fs::read(&raw).unwrap() == expected, "filtered rows of the {w} × {h} image differ");
        }
    }

    #[test]
    fn a_12k_layer_costs_its_runs_not_its_pixels() {
        // An empty 12K layer and a thin ring-like one: 59 M pixels each, a few kB of PNG (deflate's
        // ceiling is 1032:1; two bits per 258 pixels is 1032:1).
        let (w, h) = (11520u32, 5120u32);
        let empty = encoded(w, h, &[(0, w as u64 * h as u64)]);
        assert!(empty.len() < 60_000, "{} bytes", empty.len());
        let mut runs = Vec::new();
        for _ in 0..h {
            runs.extend([(0u8, 3000u64), (128, 1), (255, 60), (40, 1), (0, 8458)]);
        }
        let ring = encoded(w, h, &runs);
        assert!(ring.len() < 200_000, "{} bytes", ring.len());
        let img = image::load_from_memory(&ring).unwrap().to_luma8();
        assert!(img.as_raw() == &pixels_of(&runs));
    }

    #[test]
    fn missing_pixels_are_an_error_and_extra_ones_are_dropped() {
        let mut png = RunPng::new(5, 3);
        png.run(9, 14);
        assert!(png.finish(Vec::new()).is_err());
        let mut png = RunPng::new(5, 3);
        png.run(9, 20);
        assert_eq!(png.pixels(), 15);
    }

    #[test]
    fn png_holds_the_decoded_pixels() {
        let mut e = RleEncoder::new();
        // 5 × 3: a run crossing a row boundary, then grey, then white to the end.
        e.run(0, 7);
        e.run(128, 2);
        e.run(255, 6);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("l.png");
        write_layer_png(&path, 5, 3, &e.finish()).unwrap();
        let img = image::open(&path).unwrap().to_luma8();
        assert_eq!(img.dimensions(), (5, 3));
        assert_eq!(img.as_raw(), &[0, 0, 0, 0, 0, 0, 0, 128, 128, 255, 255, 255, 255, 255, 255]);
        let mut short = RleEncoder::new();
        short.run(0, 14);
        assert!(matches!(
            write_layer_png(&path, 5, 3, &short.finish()),
            Err(LayerPngError::Data { error: RleError::PixelCount { .. }, .. })
        ));
    }
}
