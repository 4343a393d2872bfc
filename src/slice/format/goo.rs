//! Elegoo `.goo` (spec V1.2): writer and reader.
//!
//! Layout: a 195 477-byte header, then per layer a 66-byte definition, a 4-byte data size and the
//! image data (`0x55`, RLE chunks, checksum), a `0d 0a` delimiter, and finally the 11-byte ending.
//! Big-endian throughout. The writer streams layers to a `.part` file and, on `finish`, rewrites the
//! header with the totals and renames the file into place, so a failed slice never leaves a
//! truncated job under the requested name.

use crate::printer::job::{LayerSource, PrintLayer};
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// The format version string written and expected.
pub const VERSION: &[u8; 4] = b"V3.0";
/// The fixed magic tag after the version.
pub const MAGIC: [u8; 8] = [0x07, 0x00, 0x00, 0x00, 0x44, 0x4C, 0x50, 0x00];
/// The file's last 11 bytes.
pub const ENDING: [u8; 11] = [0x00, 0x00, 0x00, 0x07, 0x00, 0x00, 0x00, 0x44, 0x4C, 0x50, 0x00];
/// Side of the small preview, pixels.
pub const SMALL_PREVIEW: usize = 116;
/// Side of the big preview, pixels.
pub const BIG_PREVIEW: usize = 290;
/// Size of the header in bytes (where the first layer starts).
pub const HEADER_SIZE: usize = 195_477;
/// Size of one layer definition (before its data size field).
pub const LAYER_DEF_SIZE: usize = 66;
/// First byte of every layer's image data.
pub const IMAGE_MAGIC: u8 = 0x55;

/// What is wrong with a `.goo` file or layer.
#[derive(Debug, thiserror::Error)]
pub enum GooError {
    /// Reading or writing failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The content breaks the format.
    #[error("{path}: {what}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong and where.
        what: String,
    },
}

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

/// Every header field of spec V1.2, in file order (version, magic tag and delimiters are fixed).
#[derive(Clone, Debug, PartialEq)]
#[allow(missing_docs)] // Field names follow the spec table one to one.
pub struct GooHeader {
    pub software_info: String,
    pub software_version: String,
    pub file_time: String,
    pub printer_name: String,
    pub printer_type: String,
    pub profile_name: String,
    pub anti_aliasing_level: u16,
    pub grey_level: u16,
    pub blur_level: u16,
    /// 116 × 116 RGB565, top row first.
    pub small_preview: Vec<u16>,
    /// 290 × 290 RGB565, top row first.
    pub big_preview: Vec<u16>,
    pub total_layers: u32,
    pub x_resolution: u16,
    pub y_resolution: u16,
    pub x_mirror: bool,
    pub y_mirror: bool,
    pub x_size_mm: f32,
    pub y_size_mm: f32,
    pub z_size_mm: f32,
    pub layer_thickness_mm: f32,
    pub exposure_s: f32,
    /// true: "static time" mode (before/after waits); false: "turn off time" mode.
    pub exposure_delay_mode: bool,
    pub turn_off_time_s: f32,
    pub bottom_before_lift_s: f32,
    pub bottom_after_lift_s: f32,
    pub bottom_after_retract_s: f32,
    pub before_lift_s: f32,
    pub after_lift_s: f32,
    pub after_retract_s: f32,
    pub bottom_exposure_s: f32,
    pub bottom_layers: u32,
    pub bottom_lift_mm: f32,
    pub bottom_lift_speed: f32,
    pub lift_mm: f32,
    pub lift_speed: f32,
    pub bottom_retract_mm: f32,
    pub bottom_retract_speed: f32,
    pub retract_mm: f32,
    pub retract_speed: f32,
    pub bottom_second_lift_mm: f32,
    pub bottom_second_lift_speed: f32,
    pub second_lift_mm: f32,
    pub second_lift_speed: f32,
    pub bottom_second_retract_mm: f32,
    pub bottom_second_retract_speed: f32,
    pub second_retract_mm: f32,
    pub second_retract_speed: f32,
    pub bottom_pwm: u16,
    pub pwm: u16,
    pub advance_mode: bool,
    pub printing_time_s: u32,
    pub total_volume_mm3: f32,
    pub total_weight_g: f32,
    pub total_price: f32,
    pub price_unit: String,
    pub layer_content_offset: u32,
    /// true: grey values span 0..=255 (false: 0..=15).
    pub grey_scale_8bit: bool,
    pub transition_layers: u16,
}

impl Default for GooHeader {
    fn default() -> Self {
        GooHeader {
            software_info: "lampshade".into(),
            software_version: env!("CARGO_PKG_VERSION").into(),
            file_time: String::new(),
            printer_name: String::new(),
            printer_type: String::new(),
            profile_name: String::new(),
            anti_aliasing_level: 1,
            grey_level: 0,
            blur_level: 0,
            small_preview: vec![0; SMALL_PREVIEW * SMALL_PREVIEW],
            big_preview: vec![0; BIG_PREVIEW * BIG_PREVIEW],
            total_layers: 0,
            x_resolution: 0,
            y_resolution: 0,
            x_mirror: false,
            y_mirror: false,
            x_size_mm: 0.0,
            y_size_mm: 0.0,
            z_size_mm: 0.0,
            layer_thickness_mm: 0.05,
            exposure_s: 0.0,
            exposure_delay_mode: false,
            turn_off_time_s: 0.0,
            bottom_before_lift_s: 0.0,
            bottom_after_lift_s: 0.0,
            bottom_after_retract_s: 0.0,
            before_lift_s: 0.0,
            after_lift_s: 0.0,
            after_retract_s: 0.0,
            bottom_exposure_s: 0.0,
            bottom_layers: 0,
            bottom_lift_mm: 0.0,
            bottom_lift_speed: 0.0,
            lift_mm: 0.0,
            lift_speed: 0.0,
            bottom_retract_mm: 0.0,
            bottom_retract_speed: 0.0,
            retract_mm: 0.0,
            retract_speed: 0.0,
            bottom_second_lift_mm: 0.0,
            bottom_second_lift_speed: 0.0,
            second_lift_mm: 0.0,
            second_lift_speed: 0.0,
            bottom_second_retract_mm: 0.0,
            bottom_second_retract_speed: 0.0,
            second_retract_mm: 0.0,
            second_retract_speed: 0.0,
            bottom_pwm: 255,
            pwm: 255,
            advance_mode: true,
            printing_time_s: 0,
            total_volume_mm3: 0.0,
            total_weight_g: 0.0,
            total_price: 0.0,
            price_unit: "$".into(),
            layer_content_offset: HEADER_SIZE as u32,
            grey_scale_8bit: true,
            transition_layers: 0,
        }
    }
}

/// Big-endian field writer into a byte buffer.
struct Put(Vec<u8>);

impl Put {
    fn bool(&mut self, v: bool) {
        self.0.push(v as u8);
    }
    fn u16(&mut self, v: u16) {
        self.0.extend_from_slice(&v.to_be_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_be_bytes());
    }
    fn f32(&mut self, v: f32) {
        self.0.extend_from_slice(&v.to_be_bytes());
    }
    /// A fixed-width string field, NUL padded (truncated at a char boundary if too long).
    fn str(&mut self, s: &str, width: usize) {
        let mut end = s.len().min(width);
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        self.0.extend_from_slice(&s.as_bytes()[..end]);
        self.0.resize(self.0.len() + width - end, 0);
    }
    fn delim(&mut self) {
        self.0.extend_from_slice(b"\r\n");
    }
}

/// Big-endian field reader over a byte slice.
struct Get<'a> {
    b: &'a [u8],
    at: usize,
}

impl Get<'_> {
    fn take(&mut self, n: usize) -> &[u8] {
        let s = &self.b[self.at..self.at + n];
        self.at += n;
        s
    }
    fn u8(&mut self) -> u8 {
        self.take(1)[0]
    }
    fn bool(&mut self) -> bool {
        self.u8() != 0
    }
    fn u16(&mut self) -> u16 {
        u16::from_be_bytes(self.take(2).try_into().unwrap())
    }
    fn u32(&mut self) -> u32 {
        u32::from_be_bytes(self.take(4).try_into().unwrap())
    }
    fn f32(&mut self) -> f32 {
        f32::from_be_bytes(self.take(4).try_into().unwrap())
    }
    fn str(&mut self, width: usize) -> String {
        let raw = self.take(width);
        let end = raw.iter().position(|&c| c == 0).unwrap_or(width);
        String::from_utf8_lossy(&raw[..end]).into_owned()
    }
    fn delim(&mut self) -> bool {
        self.take(2) == b"\r\n"
    }
}

impl GooHeader {
    /// The header's bytes, exactly `HEADER_SIZE` long.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut p = Put(Vec::with_capacity(HEADER_SIZE));
        p.0.extend_from_slice(VERSION);
        p.0.extend_from_slice(&MAGIC);
        p.str(&self.software_info, 32);
        p.str(&self.software_version, 24);
        p.str(&self.file_time, 24);
        p.str(&self.printer_name, 32);
        p.str(&self.printer_type, 32);
        p.str(&self.profile_name, 32);
        p.u16(self.anti_aliasing_level);
        p.u16(self.grey_level);
        p.u16(self.blur_level);
        for i in 0..SMALL_PREVIEW * SMALL_PREVIEW {
            p.u16(self.small_preview.get(i).copied().unwrap_or(0));
        }
        p.delim();
        for i in 0..BIG_PREVIEW * BIG_PREVIEW {
            p.u16(self.big_preview.get(i).copied().unwrap_or(0));
        }
        p.delim();
        p.u32(self.total_layers);
        p.u16(self.x_resolution);
        p.u16(self.y_resolution);
        p.bool(self.x_mirror);
        p.bool(self.y_mirror);
        p.f32(self.x_size_mm);
        p.f32(self.y_size_mm);
        p.f32(self.z_size_mm);
        p.f32(self.layer_thickness_mm);
        p.f32(self.exposure_s);
        p.bool(self.exposure_delay_mode);
        p.f32(self.turn_off_time_s);
        for v in [
            self.bottom_before_lift_s,
            self.bottom_after_lift_s,
            self.bottom_after_retract_s,
            self.before_lift_s,
            self.after_lift_s,
            self.after_retract_s,
            self.bottom_exposure_s,
        ] {
            p.f32(v);
        }
        p.u32(self.bottom_layers);
        for v in [
            self.bottom_lift_mm,
            self.bottom_lift_speed,
            self.lift_mm,
            self.lift_speed,
            self.bottom_retract_mm,
            self.bottom_retract_speed,
            self.retract_mm,
            self.retract_speed,
            self.bottom_second_lift_mm,
            self.bottom_second_lift_speed,
            self.second_lift_mm,
            self.second_lift_speed,
            self.bottom_second_retract_mm,
            self.bottom_second_retract_speed,
            self.second_retract_mm,
            self.second_retract_speed,
        ] {
            p.f32(v);
        }
        p.u16(self.bottom_pwm);
        p.u16(self.pwm);
        p.bool(self.advance_mode);
        p.u32(self.printing_time_s);
        p.f32(self.total_volume_mm3);
        p.f32(self.total_weight_g);
        p.f32(self.total_price);
        p.str(&self.price_unit, 8);
        p.u32(self.layer_content_offset);
        p.bool(self.grey_scale_8bit);
        p.u16(self.transition_layers);
        debug_assert_eq!(p.0.len(), HEADER_SIZE);
        p.0
    }

    /// Parse a header from its `HEADER_SIZE` bytes.
    pub fn from_bytes(b: &[u8]) -> Result<Self, String> {
        if b.len() < HEADER_SIZE {
            return Err(format!("header is {} bytes, a .goo header has {HEADER_SIZE}", b.len()));
        }
        if &b[0..4] != VERSION {
            return Err(format!("version is {:?}, expected \"V3.0\"", String::from_utf8_lossy(&b[0..4])));
        }
        if b[4..12] != MAGIC {
            return Err("magic tag at byte 4 is not 07 00 00 00 44 4C 50 00".into());
        }
        let mut g = Get { b, at: 12 };
        let mut h = GooHeader {
            software_info: g.str(32),
            software_version: g.str(24),
            file_time: g.str(24),
            printer_name: g.str(32),
            printer_type: g.str(32),
            profile_name: g.str(32),
            anti_aliasing_level: g.u16(),
            grey_level: g.u16(),
            blur_level: g.u16(),
            ..GooHeader::default()
        };
        h.small_preview = (0..SMALL_PREVIEW * SMALL_PREVIEW).map(|_| g.u16()).collect();
        if !g.delim() {
            return Err(format!("no 0d 0a after the small preview (byte {})", g.at - 2));
        }
        h.big_preview = (0..BIG_PREVIEW * BIG_PREVIEW).map(|_| g.u16()).collect();
        if !g.delim() {
            return Err(format!("no 0d 0a after the big preview (byte {})", g.at - 2));
        }
        h.total_layers = g.u32();
        h.x_resolution = g.u16();
        h.y_resolution = g.u16();
        h.x_mirror = g.bool();
        h.y_mirror = g.bool();
        h.x_size_mm = g.f32();
        h.y_size_mm = g.f32();
        h.z_size_mm = g.f32();
        h.layer_thickness_mm = g.f32();
        h.exposure_s = g.f32();
        h.exposure_delay_mode = g.bool();
        h.turn_off_time_s = g.f32();
        h.bottom_before_lift_s = g.f32();
        h.bottom_after_lift_s = g.f32();
        h.bottom_after_retract_s = g.f32();
        h.before_lift_s = g.f32();
        h.after_lift_s = g.f32();
        h.after_retract_s = g.f32();
        h.bottom_exposure_s = g.f32();
        h.bottom_layers = g.u32();
        h.bottom_lift_mm = g.f32();
        h.bottom_lift_speed = g.f32();
        h.lift_mm = g.f32();
        h.lift_speed = g.f32();
        h.bottom_retract_mm = g.f32();
        h.bottom_retract_speed = g.f32();
        h.retract_mm = g.f32();
        h.retract_speed = g.f32();
        h.bottom_second_lift_mm = g.f32();
        h.bottom_second_lift_speed = g.f32();
        h.second_lift_mm = g.f32();
        h.second_lift_speed = g.f32();
        h.bottom_second_retract_mm = g.f32();
        h.bottom_second_retract_speed = g.f32();
        h.second_retract_mm = g.f32();
        h.second_retract_speed = g.f32();
        h.bottom_pwm = g.u16();
        h.pwm = g.u16();
        h.advance_mode = g.bool();
        h.printing_time_s = g.u32();
        h.total_volume_mm3 = g.f32();
        h.total_weight_g = g.f32();
        h.total_price = g.f32();
        h.price_unit = g.str(8);
        h.layer_content_offset = g.u32();
        h.grey_scale_8bit = g.bool();
        h.transition_layers = g.u16();
        debug_assert_eq!(g.at, HEADER_SIZE);
        Ok(h)
    }
}

/// One layer definition of spec V1.2 (the fields before the image data).
#[derive(Clone, Debug, Default, PartialEq)]
#[allow(missing_docs)] // Field names follow the spec table one to one.
pub struct LayerDef {
    pub pause: bool,
    pub pause_z_mm: f32,
    pub z_mm: f32,
    pub exposure_s: f32,
    pub off_time_s: f32,
    pub before_lift_s: f32,
    pub after_lift_s: f32,
    pub after_retract_s: f32,
    pub lift_mm: f32,
    pub lift_speed: f32,
    pub second_lift_mm: f32,
    pub second_lift_speed: f32,
    pub retract_mm: f32,
    pub retract_speed: f32,
    pub second_retract_mm: f32,
    pub second_retract_speed: f32,
    pub pwm: u16,
}

impl LayerDef {
    /// The definition of a printer layer: single-stage lift, retract over the lift distance.
    pub fn from_print(l: &PrintLayer) -> Self {
        LayerDef {
            z_mm: l.z_mm,
            exposure_s: l.exposure_s,
            off_time_s: l.light_off_delay_s,
            lift_mm: l.lift_mm,
            lift_speed: l.lift_speed_mm_min,
            retract_mm: l.lift_mm,
            retract_speed: l.retract_speed_mm_min,
            pwm: l.pwm as u16,
            ..LayerDef::default()
        }
    }

    fn to_bytes(&self) -> [u8; LAYER_DEF_SIZE] {
        let mut p = Put(Vec::with_capacity(LAYER_DEF_SIZE));
        p.u16(self.pause as u16);
        for v in [
            self.pause_z_mm,
            self.z_mm,
            self.exposure_s,
            self.off_time_s,
            self.before_lift_s,
            self.after_lift_s,
            self.after_retract_s,
            self.lift_mm,
            self.lift_speed,
            self.second_lift_mm,
            self.second_lift_speed,
            self.retract_mm,
            self.retract_speed,
            self.second_retract_mm,
            self.second_retract_speed,
        ] {
            p.f32(v);
        }
        p.u16(self.pwm);
        p.delim();
        p.0.try_into().unwrap()
    }

    fn from_bytes(b: &[u8; LAYER_DEF_SIZE]) -> Option<Self> {
        let mut g = Get { b, at: 0 };
        let d = LayerDef {
            pause: g.u16() == 1,
            pause_z_mm: g.f32(),
            z_mm: g.f32(),
            exposure_s: g.f32(),
            off_time_s: g.f32(),
            before_lift_s: g.f32(),
            after_lift_s: g.f32(),
            after_retract_s: g.f32(),
            lift_mm: g.f32(),
            lift_speed: g.f32(),
            second_lift_mm: g.f32(),
            second_lift_speed: g.f32(),
            retract_mm: g.f32(),
            retract_speed: g.f32(),
            second_retract_mm: g.f32(),
            second_retract_speed: g.f32(),
            pwm: g.u16(),
        };
        g.delim().then_some(d)
    }
}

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
    pub fn with_buffer(mut buf: Vec<u8>) -> Self {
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
pub fn check_image_data(data: &[u8]) -> Result<(), RleError> {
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
pub fn verify_image_data(data: &[u8], pixels: u64) -> Result<(), RleError> {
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

/// Bytes written between background syncs.
const SYNC_EVERY: u64 = 64 << 20;

/// Flushes a file being written to the disk on its own thread, so the final sync finds little left.
///
/// A 300 MB job synced only at the end waits for all of it (0.3 s and more on a slow card); synced
/// as it goes, the writer never waits for the disk: a request while one runs is skipped.
struct BackgroundSync {
    wake: Option<std::sync::mpsc::SyncSender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl BackgroundSync {
    fn start(file: &File) -> Option<BackgroundSync> {
        let file = file.try_clone().ok()?;
        let (tx, rx) = std::sync::mpsc::sync_channel::<()>(1);
        let thread = std::thread::Builder::new()
            .name("goo-sync".into())
            .spawn(move || {
                // Errors surface at the final sync, which the writer checks.
                while rx.recv().is_ok() {
                    let _ = file.sync_data();
                }
            })
            .ok()?;
        Some(BackgroundSync { wake: Some(tx), thread: Some(thread) })
    }

    fn request(&self) {
        if let Some(tx) = &self.wake {
            let _ = tx.try_send(());
        }
    }

    fn stop(&mut self) {
        self.wake = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for BackgroundSync {
    fn drop(&mut self) {
        self.stop();
    }
}

/// Writes a `.goo` file layer by layer.
pub struct GooWriter {
    out: BufWriter<File>,
    part: PathBuf,
    path: PathBuf,
    header: GooHeader,
    layers: u32,
    written: u64,
    synced_at: u64,
    sync: Option<BackgroundSync>,
}

impl GooWriter {
    /// Start `path` (written as `path.part` until `finish`) with `header`'s display and settings.
    pub fn create(path: &Path, header: GooHeader) -> Result<Self, GooError> {
        let mut name = path.file_name().unwrap_or_default().to_os_string();
        name.push(".part");
        let part = path.with_file_name(name);
        let io = |source| GooError::Io { path: part.clone(), source };
        let mut out = BufWriter::with_capacity(1 << 20, File::create(&part).map_err(io)?);
        out.write_all(&header.to_bytes()).map_err(io)?;
        let sync = BackgroundSync::start(out.get_ref());
        Ok(GooWriter {
            out,
            part,
            path: path.to_path_buf(),
            header,
            layers: 0,
            written: HEADER_SIZE as u64,
            synced_at: 0,
            sync,
        })
    }

    /// Append one layer: its definition and its image data (`0x55`, chunks, checksum).
    pub fn write_layer(&mut self, def: &LayerDef, image_data: &[u8]) -> Result<(), GooError> {
        // Magic and checksum only: a full decode per layer would cost as much as making it.
        check_image_data(image_data).map_err(|e| GooError::Format {
            path: self.path.clone(),
            what: format!("layer {}: {e}", self.layers),
        })?;
        let io = |source| GooError::Io { path: self.part.clone(), source };
        self.out.write_all(&def.to_bytes()).map_err(io)?;
        self.out.write_all(&(image_data.len() as u32).to_be_bytes()).map_err(io)?;
        self.out.write_all(image_data).map_err(io)?;
        self.out.write_all(b"\r\n").map_err(io)?;
        self.layers += 1;
        self.written += (LAYER_DEF_SIZE + 6 + image_data.len()) as u64;
        if self.written - self.synced_at >= SYNC_EVERY {
            if let Some(s) = &self.sync {
                // What is still in the buffer goes with the next request.
                self.out.flush().map_err(io)?;
                s.request();
            }
            self.synced_at = self.written;
        }
        Ok(())
    }

    /// Append a printer layer (its mask is the image data).
    pub fn write_print_layer(&mut self, layer: &PrintLayer) -> Result<(), GooError> {
        self.write_layer(&LayerDef::from_print(layer), &layer.mask)
    }

    /// Write the ending, rewrite the header with `header` (its layer count set to what was written),
    /// sync, and move the file to its final name.
    pub fn finish(mut self, mut header: GooHeader) -> Result<GooHeader, GooError> {
        header.total_layers = self.layers;
        header.layer_content_offset = HEADER_SIZE as u32;
        let part = self.part.clone();
        let io = |source| GooError::Io { path: part.clone(), source };
        self.out.write_all(&ENDING).map_err(io)?;
        self.out.seek(SeekFrom::Start(0)).map_err(io)?;
        self.out.write_all(&header.to_bytes()).map_err(io)?;
        self.out.flush().map_err(io)?;
        if let Some(mut s) = self.sync.take() {
            s.stop();
        }
        self.out.get_ref().sync_all().map_err(io)?;
        std::fs::rename(&self.part, &self.path).map_err(io)?;
        self.header = header.clone();
        Ok(header)
    }

    /// The header given at creation.
    pub fn header(&self) -> &GooHeader {
        &self.header
    }
}

impl Drop for GooWriter {
    fn drop(&mut self) {
        // An unfinished writer leaves no partial file behind; after `finish` the part is gone already.
        let _ = std::fs::remove_file(&self.part);
    }
}

/// A `.goo` file opened for reading: header parsed, layer offsets indexed, layers read on demand.
pub struct GooReader {
    file: BufReader<File>,
    path: PathBuf,
    header: GooHeader,
    /// Offset of each layer's definition.
    offsets: Vec<u64>,
    /// Offset just past the last layer (where the ending starts).
    layers_end: u64,
}

impl GooReader {
    /// Open `path`, parse the header and index every layer (reading definitions and sizes only).
    pub fn open(path: &Path) -> Result<Self, GooError> {
        let io = |source| GooError::Io { path: path.to_path_buf(), source };
        let fmt = |what: String| GooError::Format { path: path.to_path_buf(), what };
        let f = File::open(path).map_err(io)?;
        let file_len = f.metadata().map_err(io)?.len();
        let mut file = BufReader::with_capacity(1 << 16, f);
        let mut head = vec![0u8; HEADER_SIZE];
        file.read_exact(&mut head).map_err(|e| {
            if e.kind() == std::io::ErrorKind::UnexpectedEof {
                fmt(format!("{file_len} bytes is too short for a .goo header ({HEADER_SIZE} bytes)"))
            } else {
                io(e)
            }
        })?;
        let header = GooHeader::from_bytes(&head).map_err(fmt)?;
        let mut at = header.layer_content_offset as u64;
        // Trust the layer count only as far as the file could hold that many layers.
        let room = file_len / (LAYER_DEF_SIZE as u64 + 4 + 2 + 2);
        let mut offsets = Vec::with_capacity((header.total_layers as u64).min(room) as usize);
        for i in 0..header.total_layers {
            if at + LAYER_DEF_SIZE as u64 + 4 > file_len {
                return Err(fmt(format!("layer {i} at byte {at} runs past the end of the file")));
            }
            offsets.push(at);
            file.seek(SeekFrom::Start(at + LAYER_DEF_SIZE as u64)).map_err(io)?;
            let mut size = [0u8; 4];
            file.read_exact(&mut size).map_err(io)?;
            at += LAYER_DEF_SIZE as u64 + 4 + u32::from_be_bytes(size) as u64 + 2;
        }
        if at + ENDING.len() as u64 != file_len {
            return Err(fmt(format!(
                "layers end at byte {at}; with the 11-byte ending the file should be {} bytes, it is {file_len}",
                at + ENDING.len() as u64
            )));
        }
        file.seek(SeekFrom::Start(at)).map_err(io)?;
        let mut end = [0u8; 11];
        file.read_exact(&mut end).map_err(io)?;
        if end != ENDING {
            return Err(fmt(format!("the ending at byte {at} is not 00 00 00 07 00 00 00 44 4C 50 00")));
        }
        Ok(GooReader { file, path: path.to_path_buf(), header, offsets, layers_end: at })
    }

    /// The parsed header.
    pub fn header(&self) -> &GooHeader {
        &self.header
    }

    /// Number of layers.
    pub fn layer_count(&self) -> u32 {
        self.offsets.len() as u32
    }

    /// Byte span of each layer in the file (definition, image data and delimiters), in order.
    pub fn layer_spans(&self) -> Vec<std::ops::Range<u64>> {
        let ends = self.offsets.iter().skip(1).copied().chain(std::iter::once(self.layers_end));
        self.offsets.iter().zip(ends).map(|(&a, b)| a..b).collect()
    }

    /// Layer `index`'s definition alone (its image data is not read).
    pub fn layer_def(&mut self, index: u32) -> Result<LayerDef, GooError> {
        let fmt = |what: String| GooError::Format { path: self.path.clone(), what };
        let Some(&at) = self.offsets.get(index as usize) else {
            return Err(fmt(format!("no layer {index} (the file has {})", self.offsets.len())));
        };
        let io = |source| GooError::Io { path: self.path.clone(), source };
        self.file.seek(SeekFrom::Start(at)).map_err(io)?;
        let mut def = [0u8; LAYER_DEF_SIZE];
        self.file.read_exact(&mut def).map_err(io)?;
        LayerDef::from_bytes(&def)
            .ok_or_else(|| fmt(format!("layer {index}: no 0d 0a after its definition (byte {at})")))
    }

    /// Layer `index`: its definition and image data, every check done (delimiters, checksum, pixels).
    pub fn read_layer(&mut self, index: u32) -> Result<(LayerDef, Vec<u8>), GooError> {
        let fmt = |what: String| GooError::Format { path: self.path.clone(), what };
        let Some(&at) = self.offsets.get(index as usize) else {
            return Err(fmt(format!("no layer {index} (the file has {})", self.offsets.len())));
        };
        let io = |source| GooError::Io { path: self.path.clone(), source };
        self.file.seek(SeekFrom::Start(at)).map_err(io)?;
        let mut def = [0u8; LAYER_DEF_SIZE];
        self.file.read_exact(&mut def).map_err(io)?;
        let def = LayerDef::from_bytes(&def)
            .ok_or_else(|| fmt(format!("layer {index}: no 0d 0a after its definition (byte {at})")))?;
        let mut size = [0u8; 4];
        self.file.read_exact(&mut size).map_err(io)?;
        let mut data = vec![0u8; u32::from_be_bytes(size) as usize + 2];
        self.file.read_exact(&mut data).map_err(io)?;
        if !data.ends_with(b"\r\n") {
            return Err(fmt(format!("layer {index}: no 0d 0a after its image data")));
        }
        data.truncate(data.len() - 2);
        let pixels = self.header.x_resolution as u64 * self.header.y_resolution as u64;
        verify_image_data(&data, pixels).map_err(|e| fmt(format!("layer {index}: {e}")))?;
        Ok((def, data))
    }
}

impl LayerSource for GooReader {
    fn layer_count(&self) -> u32 {
        GooReader::layer_count(self)
    }

    fn layer(&mut self, index: u32) -> anyhow::Result<PrintLayer> {
        let (def, mask) = self.read_layer(index)?;
        Ok(PrintLayer {
            index,
            z_mm: def.z_mm,
            exposure_s: def.exposure_s,
            light_off_delay_s: def.off_time_s,
            lift_mm: def.lift_mm,
            lift_speed_mm_min: def.lift_speed,
            retract_speed_mm_min: def.retract_speed,
            pwm: def.pwm.min(255) as u8,
            mask,
        })
    }
}

/// Now in UTC as `YYYY-MM-DD HH:MM:SS` (the `.goo` file time).
pub fn file_time_now() -> String {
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
pub fn open_job(path: &Path) -> anyhow::Result<Box<dyn LayerSource>> {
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
