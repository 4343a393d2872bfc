//! The section table: the file mark and the named sections (`HEADER`, `LAYERDEF`, `EXTRA`,
//! `MACHINE`, `MODEL`, `SUBIMGS`) as each file version has them, to and from bytes.
//!
//! A section starts with its name (12 bytes, NUL padded) and a length; which length (the payload,
//! or the whole section with its 16-byte name and length) differs by section, as UVtools records
//! Anycubic's own files: `HEADER`, `LAYERDEF` and `EXTRA` give the payload (`EXTRA` a fixed 24 whatever
//! it holds), `PREVIEW`, `MACHINE`, `MODEL` and `SUBIMGS` the whole.

use super::VERSIONS;

/// Bytes of a section's name and length.
pub const SECTION_BASE: usize = 16;
/// Bytes of one `LAYERDEF` entry.
pub const LAYER_ENTRY: usize = 32;
/// Bytes of one `SUBIMGS` entry.
pub const SUB_ENTRY: usize = 44;
/// Bytes of the grey-level table (versions 515 and later): flag, count, 16 levels, a spare word.
pub const COLOR_TABLE: usize = 8 + 16 + 4;
/// Bytes of the whole `EXTRA` section.
pub const EXTRA: usize = SECTION_BASE + 56;
/// Bytes of the software block (versions 517 and later; it has no section name).
pub const SOFTWARE: usize = 164;
/// Bytes of the whole `MODEL` section.
pub const MODEL: usize = SECTION_BASE + 32;

/// Little-endian field writer.
pub(super) struct Put(pub(super) Vec<u8>);

impl Put {
    pub(super) fn u16(&mut self, v: u16) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub(super) fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub(super) fn f32(&mut self, v: f32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    /// A fixed-width string, NUL padded; at least one NUL stays (the readers look for it).
    pub(super) fn str(&mut self, s: &str, width: usize) {
        let mut end = s.len().min(width - 1);
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        self.0.extend_from_slice(&s.as_bytes()[..end]);
        self.0.resize(self.0.len() + width - end, 0);
    }
    /// A section's name and length.
    pub(super) fn section(&mut self, name: &str, len: usize) {
        self.str(name, 12);
        self.u32(len as u32);
    }
}

/// Little-endian field reader over bytes whose length the caller has checked.
pub(super) struct Get<'a> {
    pub(super) b: &'a [u8],
    pub(super) at: usize,
}

impl Get<'_> {
    pub(super) fn u16(&mut self) -> u16 {
        let v = u16::from_le_bytes(self.b[self.at..self.at + 2].try_into().unwrap());
        self.at += 2;
        v
    }
    pub(super) fn u32(&mut self) -> u32 {
        let v = u32::from_le_bytes(self.b[self.at..self.at + 4].try_into().unwrap());
        self.at += 4;
        v
    }
    pub(super) fn f32(&mut self) -> f32 {
        f32::from_bits(self.u32())
    }
    pub(super) fn str(&mut self, width: usize) -> String {
        let field = &self.b[self.at..self.at + width];
        self.at += width;
        let end = field.iter().position(|&c| c == 0).unwrap_or(width);
        String::from_utf8_lossy(&field[..end]).into_owned()
    }
    /// A section's name and length.
    pub(super) fn section(&mut self) -> (String, u32) {
        (self.str(12), self.u32())
    }
}

/// The file mark: version, number of tables and the address of each (0: absent).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
#[allow(missing_docs)] // One field per address, named as UVtools names them.
pub struct FileMark {
    pub version: u32,
    pub tables: u32,
    pub header: u32,
    pub software: u32,
    pub preview: u32,
    pub color_table: u32,
    pub layer_def: u32,
    pub extra: u32,
    pub machine: u32,
    pub layer_image: u32,
    pub model: u32,
    pub sub_layer_def: u32,
    pub preview2: u32,
}

impl FileMark {
    /// Bytes of the file mark in `version` (516 adds the machine's address, 517 the model's, 518
    /// the sub-layer table's and the second preview's).
    pub fn size(version: u32) -> usize {
        match version {
            ..=515 => 48,
            516 => 52,
            517 => 56,
            _ => 64,
        }
    }

    /// Tables the mark counts in `version` (UVtools: 4, 5, 8, 9, 11).
    pub fn tables_for(version: u32) -> u32 {
        match version {
            ..=1 => 4,
            515 => 5,
            516 => 8,
            517 => 9,
            _ => 11,
        }
    }

    /// The mark's bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let v = self.version;
        let mut p = Put(Vec::with_capacity(Self::size(v)));
        p.0.extend_from_slice(super::MARK);
        for a in [self.version, self.tables, self.header, self.software, self.preview, self.color_table] {
            p.u32(a);
        }
        p.u32(self.layer_def);
        p.u32(self.extra);
        if v >= 516 {
            p.u32(self.machine);
        }
        p.u32(self.layer_image);
        if v >= 517 {
            p.u32(self.model);
        }
        if v >= 518 {
            p.u32(self.sub_layer_def);
            p.u32(self.preview2);
        }
        p.0
    }

    /// The mark from the file's first bytes: `Err` says what is wrong.
    pub fn from_bytes(b: &[u8]) -> Result<FileMark, String> {
        if b.len() < 16 || b[..12] != super::MARK[..] {
            return Err(format!(
                "no file mark: the first 12 bytes are {:02x?}, not \"ANYCUBIC\" and four NULs",
                &b[..b.len().min(12)]
            ));
        }
        let version = u32::from_le_bytes(b[12..16].try_into().unwrap());
        if !VERSIONS.contains(&version) {
            return Err(format!("file version {version} (byte 12) is none of {VERSIONS:?}"));
        }
        let size = Self::size(version);
        if b.len() < size {
            return Err(format!(
                "the version {version} file mark needs {size} bytes, the file has {}",
                b.len()
            ));
        }
        let mut g = Get { b, at: 12 };
        let mut m = FileMark { version: g.u32(), ..FileMark::default() };
        m.tables = g.u32();
        m.header = g.u32();
        m.software = g.u32();
        m.preview = g.u32();
        m.color_table = g.u32();
        m.layer_def = g.u32();
        m.extra = g.u32();
        if version >= 516 {
            m.machine = g.u32();
        }
        m.layer_image = g.u32();
        if version >= 517 {
            m.model = g.u32();
        }
        if version >= 518 {
            m.sub_layer_def = g.u32();
            m.preview2 = g.u32();
        }
        Ok(m)
    }
}

/// The `HEADER` section's fields (speeds in mm/s, as the format stores them).
#[derive(Clone, Debug, Default, PartialEq)]
#[allow(missing_docs)] // Field names follow UVtools' one to one.
pub struct Header {
    pub pixel_size_um: f32,
    pub layer_height_mm: f32,
    pub exposure_s: f32,
    pub wait_before_cure_s: f32,
    pub bottom_exposure_s: f32,
    pub bottom_layers: f32,
    pub lift_mm: f32,
    pub lift_speed_mm_s: f32,
    pub retract_speed_mm_s: f32,
    pub volume_ml: f32,
    pub anti_aliasing: u32,
    pub resolution_x: u32,
    pub resolution_y: u32,
    pub weight_g: f32,
    pub price: f32,
    pub price_currency: u32,
    pub per_layer_override: u32,
    pub print_time_s: u32,
    pub transition_layers: u32,
    pub transition_type: u32,
    /// 516 and later: 1 lets the printer use `EXTRA`'s two-stage motion.
    pub advanced_mode: u32,
    /// 517 and later.
    pub grey: u16,
    /// 517 and later.
    pub blur_level: u16,
    /// 517 and later.
    pub resin_type: u32,
    /// 518 and later.
    pub intelligent_mode: u32,
}

impl Header {
    /// Payload bytes of `HEADER` in `version` (UVtools: 80, 84, 92, 96).
    pub fn payload_len(version: u32) -> usize {
        match version {
            ..=515 => 80,
            516 => 84,
            517 => 92,
            _ => 96,
        }
    }

    /// The whole section in `version`.
    pub fn to_bytes(&self, version: u32) -> Vec<u8> {
        let len = Self::payload_len(version);
        let mut p = Put(Vec::with_capacity(SECTION_BASE + len));
        p.section("HEADER", len);
        for v in [
            self.pixel_size_um,
            self.layer_height_mm,
            self.exposure_s,
            self.wait_before_cure_s,
            self.bottom_exposure_s,
            self.bottom_layers,
            self.lift_mm,
            self.lift_speed_mm_s,
            self.retract_speed_mm_s,
            self.volume_ml,
        ] {
            p.f32(v);
        }
        p.u32(self.anti_aliasing);
        p.u32(self.resolution_x);
        p.u32(self.resolution_y);
        p.f32(self.weight_g);
        p.f32(self.price);
        for v in [
            self.price_currency,
            self.per_layer_override,
            self.print_time_s,
            self.transition_layers,
            self.transition_type,
        ] {
            p.u32(v);
        }
        if len >= 84 {
            p.u32(self.advanced_mode);
        }
        if len >= 92 {
            p.u16(self.grey);
            p.u16(self.blur_level);
            p.u32(self.resin_type);
        }
        if len >= 96 {
            p.u32(self.intelligent_mode);
        }
        p.0
    }

    /// The section from its bytes (`b` starts at its name and holds at least the whole section as
    /// its length says): the fields its length covers, as UVtools reads them.
    pub fn from_bytes(b: &[u8]) -> Result<Header, String> {
        let mut g = Get { b, at: 0 };
        let (name, len) = g.section();
        if name != "HEADER" {
            return Err(format!("the section there is named {name:?}, not \"HEADER\""));
        }
        let len = len as usize;
        if len < 80 || b.len() < SECTION_BASE + len {
            return Err(format!(
                "HEADER says it has {len} bytes; at least 80 are needed and the file has them"
            ));
        }
        let mut f = [0f32; 10];
        for v in &mut f {
            *v = g.f32();
        }
        let mut h = Header {
            pixel_size_um: f[0],
            layer_height_mm: f[1],
            exposure_s: f[2],
            wait_before_cure_s: f[3],
            bottom_exposure_s: f[4],
            bottom_layers: f[5],
            lift_mm: f[6],
            lift_speed_mm_s: f[7],
            retract_speed_mm_s: f[8],
            volume_ml: f[9],
            anti_aliasing: g.u32(),
            resolution_x: g.u32(),
            resolution_y: g.u32(),
            weight_g: g.f32(),
            price: g.f32(),
            price_currency: g.u32(),
            per_layer_override: g.u32(),
            print_time_s: g.u32(),
            transition_layers: g.u32(),
            transition_type: g.u32(),
            ..Header::default()
        };
        if len >= 84 {
            h.advanced_mode = g.u32();
        }
        if len >= 92 {
            h.grey = g.u16();
            h.blur_level = g.u16();
            h.resin_type = g.u32();
        }
        if len >= 96 {
            h.intelligent_mode = g.u32();
        }
        Ok(h)
    }
}

/// One `LAYERDEF` entry (speeds in mm/s).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LayerEntry {
    /// Address of the layer's image data.
    pub address: u32,
    /// Bytes of image data.
    pub length: u32,
    /// Lift distance, mm.
    pub lift_mm: f32,
    /// Lift speed, mm/s.
    pub lift_speed_mm_s: f32,
    /// Exposure, s.
    pub exposure_s: f32,
    /// This layer's thickness, mm (its top is the sum of the thicknesses up to it).
    pub layer_height_mm: f32,
    /// Lit pixels (PrusaSlicer leaves 0).
    pub nonzero_pixels: u32,
}

impl LayerEntry {
    /// The entry's 32 bytes.
    pub fn to_bytes(&self) -> [u8; LAYER_ENTRY] {
        let mut p = Put(Vec::with_capacity(LAYER_ENTRY));
        p.u32(self.address);
        p.u32(self.length);
        p.f32(self.lift_mm);
        p.f32(self.lift_speed_mm_s);
        p.f32(self.exposure_s);
        p.f32(self.layer_height_mm);
        p.u32(self.nonzero_pixels);
        p.u32(0);
        p.0.try_into().unwrap()
    }

    /// The entry from its 32 bytes.
    pub fn from_bytes(b: &[u8; LAYER_ENTRY]) -> LayerEntry {
        let mut g = Get { b, at: 0 };
        LayerEntry {
            address: g.u32(),
            length: g.u32(),
            lift_mm: g.f32(),
            lift_speed_mm_s: g.f32(),
            exposure_s: g.f32(),
            layer_height_mm: g.f32(),
            nonzero_pixels: g.u32(),
        }
    }
}

/// The grey-level table of versions 515 and later: 16 levels, level k (1-based) at 255·k/aa.
pub fn color_table(aa: u8) -> [u8; COLOR_TABLE] {
    let mut p = Put(Vec::with_capacity(COLOR_TABLE));
    p.u32(0);
    p.u32(16);
    let step = 255.0 / aa.max(1) as f32;
    for k in 1..=16 {
        p.0.push((k as f32 * step).min(255.0) as u8);
    }
    p.u32(0);
    p.0.try_into().unwrap()
}

/// One lift-and-retract (single stage here: the second stage is 0 mm), mm and mm/s.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Motion {
    /// First-stage lift, mm.
    pub lift_mm: f32,
    /// First-stage lift speed, mm/s.
    pub lift_speed_mm_s: f32,
    /// Second-stage lift, mm.
    pub lift2_mm: f32,
    /// Second-stage lift speed, mm/s.
    pub lift2_speed_mm_s: f32,
    /// Retract speed, mm/s.
    pub retract_speed_mm_s: f32,
    /// Second-stage retract speed, mm/s.
    pub retract2_speed_mm_s: f32,
}

/// The `EXTRA` section (516 and later): bottom and normal motion.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Extra {
    /// Bottom layers' motion.
    pub bottom: Motion,
    /// Normal layers' motion.
    pub normal: Motion,
}

impl Extra {
    /// The whole section; its length field says 24, as in Anycubic's files (UVtools).
    pub fn to_bytes(&self) -> [u8; EXTRA] {
        let mut p = Put(Vec::with_capacity(EXTRA));
        p.section("EXTRA", 24);
        for m in [self.bottom, self.normal] {
            p.u32(2);
            // UVtools' field order: lift 1, speed 1, retract 2, lift 2, speed 2, retract 1.
            for v in [
                m.lift_mm,
                m.lift_speed_mm_s,
                m.retract2_speed_mm_s,
                m.lift2_mm,
                m.lift2_speed_mm_s,
                m.retract_speed_mm_s,
            ] {
                p.f32(v);
            }
        }
        p.0.try_into().unwrap()
    }

    /// The section from its bytes (at least [`EXTRA`]).
    pub fn from_bytes(b: &[u8]) -> Result<Extra, String> {
        let mut g = Get { b, at: 0 };
        let (name, _) = g.section();
        if name != "EXTRA" {
            return Err(format!("the section there is named {name:?}, not \"EXTRA\""));
        }
        let mut motion = || {
            let _count = g.u32();
            let (lift_mm, lift_speed_mm_s, retract2_speed_mm_s) = (g.f32(), g.f32(), g.f32());
            let (lift2_mm, lift2_speed_mm_s, retract_speed_mm_s) = (g.f32(), g.f32(), g.f32());
            Motion {
                lift_mm,
                lift_speed_mm_s,
                lift2_mm,
                lift2_speed_mm_s,
                retract_speed_mm_s,
                retract2_speed_mm_s,
            }
        };
        let bottom = motion();
        let normal = motion();
        Ok(Extra { bottom, normal })
    }
}

/// The `MACHINE` section (516 and later).
#[derive(Clone, Debug, Default, PartialEq)]
#[allow(missing_docs)] // Field names follow UVtools' one to one.
pub struct MachineSection {
    pub name: String,
    pub image_format: String,
    pub max_aa: u32,
    pub property_fields: u32,
    pub display_mm: [f32; 2],
    pub z_max_mm: f32,
    pub max_file_version: u32,
    pub background: u32,
    /// 518 and later.
    pub pixel_um: [f32; 2],
    /// 518 and later.
    pub resolution_px: [u16; 2],
}

impl MachineSection {
    /// Bytes of the whole section in `version` (156; 224 from 518).
    pub fn size(version: u32) -> usize {
        if version >= 518 {
            224
        } else {
            156
        }
    }

    /// The whole section in `version`.
    pub fn to_bytes(&self, version: u32) -> Vec<u8> {
        let size = Self::size(version);
        let mut p = Put(Vec::with_capacity(size));
        p.section("MACHINE", size);
        p.str(&self.name, 96);
        p.str(&self.image_format, 16);
        p.u32(self.max_aa);
        p.u32(self.property_fields);
        p.f32(self.display_mm[0]);
        p.f32(self.display_mm[1]);
        p.f32(self.z_max_mm);
        p.u32(self.max_file_version);
        p.u32(self.background);
        if version >= 518 {
            p.f32(self.pixel_um[0]);
            p.f32(self.pixel_um[1]);
            p.0.resize(p.0.len() + 32, 0);
            p.u32(1); // one display
            p.u32(0);
            p.u16(self.resolution_px[0]);
            p.u16(self.resolution_px[1]);
            p.0.resize(size, 0);
        }
        p.0
    }

    /// The section from its bytes (`b` holds at least 156 bytes from its name).
    pub fn from_bytes(b: &[u8]) -> Result<MachineSection, String> {
        let mut g = Get { b, at: 0 };
        let (name, len) = g.section();
        if name != "MACHINE" {
            return Err(format!("the section there is named {name:?}, not \"MACHINE\""));
        }
        let len = len as usize;
        if len < 156 || b.len() < len {
            return Err(format!(
                "MACHINE says it has {len} bytes; at least 156 are needed and the file has them"
            ));
        }
        let mut m = MachineSection {
            name: g.str(96),
            image_format: g.str(16),
            max_aa: g.u32(),
            property_fields: g.u32(),
            display_mm: [g.f32(), g.f32()],
            z_max_mm: g.f32(),
            max_file_version: g.u32(),
            background: g.u32(),
            ..MachineSection::default()
        };
        if len >= 224 {
            m.pixel_um = [g.f32(), g.f32()];
            g.at += 32 + 8;
            m.resolution_px = [g.u16(), g.u16()];
        }
        Ok(m)
    }
}

/// The software block (517 and later): who wrote the file.
pub fn software_block() -> [u8; SOFTWARE] {
    let mut p = Put(Vec::with_capacity(SOFTWARE));
    p.str("lampshade", 32);
    p.u32(SOFTWARE as u32);
    p.str(env!("CARGO_PKG_VERSION"), 32);
    p.str(std::env::consts::OS, 64);
    p.str("", 32);
    p.0.try_into().unwrap()
}

/// The `MODEL` section (517 and later): the part's bounds, mm, x and y from the display's centre.
pub fn model_section(min: [f32; 3], max: [f32; 3]) -> [u8; MODEL] {
    let mut p = Put(Vec::with_capacity(MODEL));
    p.section("MODEL", MODEL);
    for v in min.into_iter().chain(max) {
        p.f32(v);
    }
    p.u32(0); // no supports
    p.f32(0.0);
    p.0.try_into().unwrap()
}

/// Bytes of the whole `SUBIMGS` section for `layers` layers.
pub fn sub_images_size(layers: u32) -> usize {
    SECTION_BASE + 8 + SUB_ENTRY * layers as usize
}

/// The `SUBIMGS` section (518): the layer data's addresses and lengths again.
pub fn sub_images(entries: &[LayerEntry]) -> Vec<u8> {
    let size = sub_images_size(entries.len() as u32);
    let mut p = Put(Vec::with_capacity(size));
    p.section("SUBIMGS", size);
    p.u32(entries.len() as u32);
    p.u32(1);
    for e in entries {
        p.u32(e.address);
        p.u32(e.length);
        p.u32(e.nonzero_pixels);
        p.0.resize(p.0.len() + 32, 0);
    }
    p.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_mark_sizes_follow_the_version() {
        for v in VERSIONS {
            let m = FileMark {
                version: v,
                tables: FileMark::tables_for(v),
                layer_image: 7,
                ..FileMark::default()
            };
            let b = m.to_bytes();
            assert_eq!(b.len(), FileMark::size(v), "version {v}");
            assert_eq!(FileMark::from_bytes(&b).unwrap(), m);
        }
        assert!(FileMark::from_bytes(b"ANYCUBIC\0\0\0\0\x02\0\0\0").unwrap_err().contains("version 2"));
        assert!(FileMark::from_bytes(b"ANYCUBIX\0\0\0\0\x01\0\0\0").unwrap_err().contains("no file mark"));
    }

    #[test]
    fn sections_have_the_lengths_uvtools_records() {
        for (v, len) in [(1, 80), (515, 80), (516, 84), (517, 92), (518, 96)] {
            let h = Header { resolution_x: 3840, grey: 3, intelligent_mode: 1, ..Header::default() };
            let b = h.to_bytes(v);
            assert_eq!(b.len(), SECTION_BASE + len);
            let back = Header::from_bytes(&b).unwrap();
            assert_eq!(back.resolution_x, 3840);
            assert_eq!(back.grey, if v >= 517 { 3 } else { 0 });
            assert_eq!(back.intelligent_mode, (v >= 518) as u32);
        }
        let m = MachineSection {
            name: "Photon Mono M5s".into(),
            resolution_px: [11520, 5120],
            ..Default::default()
        };
        assert_eq!(m.to_bytes(516).len(), 156);
        let b = m.to_bytes(518);
        assert_eq!(b.len(), 224);
        assert_eq!(MachineSection::from_bytes(&b).unwrap(), m);
        let e = Extra { bottom: Motion { lift_mm: 8.0, ..Motion::default() }, normal: Motion::default() };
        assert_eq!(Extra::from_bytes(&e.to_bytes()).unwrap(), e);
        assert_eq!(
            color_table(16)[8..24],
            [15, 31, 47, 63, 79, 95, 111, 127, 143, 159, 175, 191, 207, 223, 239, 255]
        );
    }
}
