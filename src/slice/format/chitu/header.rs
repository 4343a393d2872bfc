//! The header records: the fixed file header, the print parameters, the slicer info (with the
//! machine name after it), the v4 parameter block, and each preview's image header.
//!
//! Field order and meaning from cbiffle/catibo `doc/cbddlp-ctb.adoc` (its "ExtConfig" is the print
//! parameters, "ExtConfig2" the slicer info), mariner `mariner/file_formats/ctb.py` and UVtools'
//! `ChituboxFile.cs` (v4 block), checked against Chitubox's own `stairs.ctb`.

use super::fields::{Get, Put};
use super::*;

/// The fixed header at byte 0 (28 little-endian words).
#[derive(Clone, Debug, Default, PartialEq)]
#[allow(missing_docs)] // Field names follow catibo's table one to one.
pub struct FileHeader {
    pub magic: u32,
    pub version: u32,
    pub bed_mm: [f32; 3],
    /// Height of the printed part: the last layer's z.
    pub total_height_mm: f32,
    pub layer_height_mm: f32,
    pub exposure_s: f32,
    pub bottom_exposure_s: f32,
    pub light_off_s: f32,
    pub bottom_layers: u32,
    pub resolution_px: [u32; 2],
    pub large_preview_at: u32,
    pub layer_table_at: u32,
    /// Layers (records in the first plane of the layer table).
    pub layers: u32,
    pub small_preview_at: u32,
    pub print_time_s: u32,
    /// 0: normal projection; 1: the image is mirrored left to right (LCD panels).
    pub projector: u32,
    pub params_at: u32,
    pub params_size: u32,
    /// Bit planes per layer (`.cbddlp` / `.photon` anti-aliasing); 1 in a `.ctb`.
    pub planes: u32,
    pub pwm: u16,
    pub bottom_pwm: u16,
    /// Layer scrambling seed; 0: the layer data is stored plain.
    pub key: u32,
    pub slicer_at: u32,
    pub slicer_size: u32,
}

impl FileHeader {
    /// The header's `HEADER_SIZE` bytes.
    pub(super) fn to_bytes(&self) -> Vec<u8> {
        let mut p = Put::with_capacity(HEADER_SIZE);
        p.u32(self.magic);
        p.u32(self.version);
        for v in self.bed_mm {
            p.f32(v);
        }
        p.zeros(8);
        for v in [
            self.total_height_mm,
            self.layer_height_mm,
            self.exposure_s,
            self.bottom_exposure_s,
            self.light_off_s,
        ] {
            p.f32(v);
        }
        for v in [
            self.bottom_layers,
            self.resolution_px[0],
            self.resolution_px[1],
            self.large_preview_at,
            self.layer_table_at,
            self.layers,
            self.small_preview_at,
            self.print_time_s,
            self.projector,
            self.params_at,
            self.params_size,
            self.planes,
        ] {
            p.u32(v);
        }
        p.u16(self.pwm);
        p.u16(self.bottom_pwm);
        p.u32(self.key);
        p.u32(self.slicer_at);
        p.u32(self.slicer_size);
        debug_assert_eq!(p.0.len(), HEADER_SIZE);
        p.0
    }

    /// Parse the header from its `HEADER_SIZE` bytes (magic and version are checked by the caller).
    pub(super) fn from_bytes(b: &[u8; HEADER_SIZE]) -> FileHeader {
        let mut g = Get::new(b);
        let magic = g.u32();
        let version = g.u32();
        let bed_mm = [g.f32(), g.f32(), g.f32()];
        g.skip(8);
        FileHeader {
            magic,
            version,
            bed_mm,
            total_height_mm: g.f32(),
            layer_height_mm: g.f32(),
            exposure_s: g.f32(),
            bottom_exposure_s: g.f32(),
            light_off_s: g.f32(),
            bottom_layers: g.u32(),
            resolution_px: [g.u32(), g.u32()],
            large_preview_at: g.u32(),
            layer_table_at: g.u32(),
            layers: g.u32(),
            small_preview_at: g.u32(),
            print_time_s: g.u32(),
            projector: g.u32(),
            params_at: g.u32(),
            params_size: g.u32(),
            planes: g.u32(),
            pwm: g.u16(),
            bottom_pwm: g.u16(),
            key: g.u32(),
            slicer_at: g.u32(),
            slicer_size: g.u32(),
        }
    }
}

/// The print parameters (catibo's `ExtConfig`), 60 bytes.
#[derive(Clone, Debug, Default, PartialEq)]
#[allow(missing_docs)] // Field names follow catibo's table one to one.
pub struct PrintParams {
    pub bottom_lift_mm: f32,
    pub bottom_lift_speed: f32,
    /// Total lift distance (in v4 the first and second stage together).
    pub lift_mm: f32,
    pub lift_speed: f32,
    pub retract_speed: f32,
    pub volume_ml: f32,
    pub weight_g: f32,
    pub cost: f32,
    pub bottom_light_off_s: f32,
    pub light_off_s: f32,
    pub bottom_layers: u32,
}

impl PrintParams {
    pub(super) fn to_bytes(&self) -> Vec<u8> {
        let mut p = Put::with_capacity(PARAMS_SIZE);
        for v in [
            self.bottom_lift_mm,
            self.bottom_lift_speed,
            self.lift_mm,
            self.lift_speed,
            self.retract_speed,
            self.volume_ml,
            self.weight_g,
            self.cost,
            self.bottom_light_off_s,
            self.light_off_s,
        ] {
            p.f32(v);
        }
        p.u32(self.bottom_layers);
        p.zeros(16);
        debug_assert_eq!(p.0.len(), PARAMS_SIZE);
        p.0
    }

    pub(super) fn from_bytes(b: &[u8; PARAMS_SIZE]) -> PrintParams {
        let mut g = Get::new(b);
        PrintParams {
            bottom_lift_mm: g.f32(),
            bottom_lift_speed: g.f32(),
            lift_mm: g.f32(),
            lift_speed: g.f32(),
            retract_speed: g.f32(),
            volume_ml: g.f32(),
            weight_g: g.f32(),
            cost: g.f32(),
            bottom_light_off_s: g.f32(),
            light_off_s: g.f32(),
            bottom_layers: g.u32(),
        }
    }
}

/// The slicer info (catibo's `ExtConfig2`), 76 bytes; the machine name follows it.
#[derive(Clone, Debug, Default, PartialEq)]
#[allow(missing_docs)] // Field names follow catibo's and UVtools' tables.
pub struct SlicerInfo {
    pub bottom_lift2_mm: f32,
    pub bottom_lift_speed2: f32,
    pub lift2_mm: f32,
    pub lift_speed2: f32,
    pub retract2_mm: f32,
    pub retract_speed2: f32,
    pub rest_after_lift_s: f32,
    pub machine_name_at: u32,
    pub machine_name_len: u32,
    /// Chitubox writes 0x07 / 0x0F (no AA / AA) in a `.ctb`, 0 / 8 in a `.cbddlp`.
    pub aa_flag: u8,
    /// Per-layer settings honoured: 0x10 × version in a `.ctb` that uses them, else 0.
    pub per_layer: u8,
    pub timestamp_min: u32,
    /// The anti-aliasing level the slicer used.
    pub aa_level: u32,
    /// Slicer version, one byte each from the most significant: release, major, minor, patch.
    pub software_version: u32,
    pub rest_after_retract_s: f32,
    pub rest_after_lift2_s: f32,
    pub transition_layers: u32,
    /// Where the v4 parameter block is (v4 only, else 0).
    pub params_v4_at: u32,
}

impl SlicerInfo {
    pub(super) fn to_bytes(&self) -> Vec<u8> {
        let mut p = Put::with_capacity(SLICER_SIZE);
        for v in [
            self.bottom_lift2_mm,
            self.bottom_lift_speed2,
            self.lift2_mm,
            self.lift_speed2,
            self.retract2_mm,
            self.retract_speed2,
            self.rest_after_lift_s,
        ] {
            p.f32(v);
        }
        p.u32(self.machine_name_at);
        p.u32(self.machine_name_len);
        p.u8(self.aa_flag);
        p.u16(0);
        p.u8(self.per_layer);
        p.u32(self.timestamp_min);
        p.u32(self.aa_level);
        p.u32(self.software_version);
        p.f32(self.rest_after_retract_s);
        p.f32(self.rest_after_lift2_s);
        p.u32(self.transition_layers);
        p.u32(self.params_v4_at);
        p.zeros(8);
        debug_assert_eq!(p.0.len(), SLICER_SIZE);
        p.0
    }

    pub(super) fn from_bytes(b: &[u8; SLICER_SIZE]) -> SlicerInfo {
        let mut g = Get::new(b);
        let mut s = SlicerInfo {
            bottom_lift2_mm: g.f32(),
            bottom_lift_speed2: g.f32(),
            lift2_mm: g.f32(),
            lift_speed2: g.f32(),
            retract2_mm: g.f32(),
            retract_speed2: g.f32(),
            rest_after_lift_s: g.f32(),
            machine_name_at: g.u32(),
            machine_name_len: g.u32(),
            aa_flag: g.u8(),
            ..SlicerInfo::default()
        };
        g.skip(2);
        s.per_layer = g.u8();
        s.timestamp_min = g.u32();
        s.aa_level = g.u32();
        s.software_version = g.u32();
        s.rest_after_retract_s = g.f32();
        s.rest_after_lift2_s = g.f32();
        s.transition_layers = g.u32();
        s.params_v4_at = g.u32();
        s
    }

    /// The slicer version as mariner prints it: "release.major.minor.patch".
    pub fn version_string(&self) -> String {
        let b = self.software_version.to_be_bytes();
        format!("{}.{}.{}.{}", b[0], b[1], b[2], b[3])
    }
}

/// The v4 parameter block (464 bytes): second-stage motion, rest times, the notice's place.
#[derive(Clone, Debug, Default, PartialEq)]
#[allow(missing_docs)] // Field names follow UVtools' `PrintParametersV4`.
pub struct ParamsV4 {
    pub bottom_retract_speed: f32,
    pub bottom_retract_speed2: f32,
    pub rest_after_retract_s: f32,
    pub rest_after_lift_s: f32,
    pub rest_before_lift_s: f32,
    pub bottom_retract2_mm: f32,
    pub last_layer_index: u32,
    pub disclaimer_at: u32,
    pub disclaimer_len: u32,
}

impl ParamsV4 {
    pub(super) fn to_bytes(&self) -> Vec<u8> {
        let mut p = Put::with_capacity(PARAMS_V4_SIZE);
        p.f32(self.bottom_retract_speed);
        p.f32(self.bottom_retract_speed2);
        // Chitubox files carry 4.0 in the two words after each padding word, and 5 in the
        // third unknown word (UVtools' notes); their meaning is not known.
        p.u32(0);
        p.f32(4.0);
        p.u32(0);
        p.f32(4.0);
        p.f32(self.rest_after_retract_s);
        p.f32(self.rest_after_lift_s);
        p.f32(self.rest_before_lift_s);
        p.f32(self.bottom_retract2_mm);
        p.u32(0);
        p.u32(0);
        p.u32(5);
        p.u32(self.last_layer_index);
        p.zeros(16);
        p.u32(self.disclaimer_at);
        p.u32(self.disclaimer_len);
        // The resin parameters' address (v5 only), then the reserved bytes.
        p.u32(0);
        p.zeros(PARAMS_V4_SIZE - p.0.len());
        p.0
    }

    pub(super) fn from_bytes(b: &[u8; PARAMS_V4_SIZE]) -> ParamsV4 {
        let mut g = Get::new(b);
        let bottom_retract_speed = g.f32();
        let bottom_retract_speed2 = g.f32();
        g.skip(16);
        let mut v = ParamsV4 {
            bottom_retract_speed,
            bottom_retract_speed2,
            rest_after_retract_s: g.f32(),
            rest_after_lift_s: g.f32(),
            rest_before_lift_s: g.f32(),
            bottom_retract2_mm: g.f32(),
            ..ParamsV4::default()
        };
        g.skip(12);
        v.last_layer_index = g.u32();
        g.skip(16);
        v.disclaimer_at = g.u32();
        v.disclaimer_len = g.u32();
        v
    }
}

/// A preview's image header (32 bytes): its size and where its RLE data is.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PreviewHeader {
    /// Width and height, pixels.
    pub size: [u32; 2],
    /// Offset of the image data.
    pub data_at: u32,
    /// Length of the image data, bytes.
    pub data_len: u32,
}

impl PreviewHeader {
    pub(super) fn to_bytes(self) -> Vec<u8> {
        let mut p = Put::with_capacity(PREVIEW_HEADER_SIZE);
        for v in [self.size[0], self.size[1], self.data_at, self.data_len] {
            p.u32(v);
        }
        p.zeros(16);
        p.0
    }

    pub(super) fn from_bytes(b: &[u8; PREVIEW_HEADER_SIZE]) -> PreviewHeader {
        let mut g = Get::new(b);
        PreviewHeader { size: [g.u32(), g.u32()], data_at: g.u32(), data_len: g.u32() }
    }
}

/// Every header record of a ChiTu file, as read.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ChituHeader {
    /// The fixed header.
    pub file: FileHeader,
    /// The print parameters (absent in version 1 files).
    pub params: Option<PrintParams>,
    /// The slicer info (absent in version 1 files).
    pub slicer: Option<SlicerInfo>,
    /// The machine name the slicer info points at ("" without one).
    pub machine_name: String,
    /// The v4 parameter block (`.ctb` v4 only).
    pub v4: Option<ParamsV4>,
    /// The large and the small preview's image headers (absent where the offset is 0).
    pub previews: [Option<PreviewHeader>; 2],
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_have_their_sizes_and_round_trip() {
        let h = FileHeader {
            magic: MAGIC_CTB,
            version: 3,
            bed_mm: [68.04, 120.96, 150.0],
            total_height_mm: 20.0,
            resolution_px: [1440, 2560],
            layers: 400,
            pwm: 255,
            bottom_pwm: 200,
            key: 0x2ae2_8209,
            slicer_size: 76,
            ..FileHeader::default()
        };
        let b = h.to_bytes();
        assert_eq!(b.len(), HEADER_SIZE);
        // The offsets mariner and catibo give: resolution at 0x34, layer count 0x44, key 0x64.
        assert_eq!(&b[0x34..0x38], &1440u32.to_le_bytes());
        assert_eq!(&b[0x44..0x48], &400u32.to_le_bytes());
        assert_eq!(&b[0x64..0x68], &0x2ae2_8209u32.to_le_bytes());
        assert_eq!(FileHeader::from_bytes(&b.try_into().unwrap()), h);

        let p = PrintParams { lift_mm: 5.0, volume_ml: 7.75, bottom_layers: 5, ..PrintParams::default() };
        let b = p.to_bytes();
        assert_eq!(b.len(), PARAMS_SIZE);
        assert_eq!(PrintParams::from_bytes(&b.try_into().unwrap()), p);

        let s = SlicerInfo {
            machine_name_at: 10_072,
            machine_name_len: 15,
            aa_flag: 0x0f,
            per_layer: 0x30,
            aa_level: 4,
            software_version: 0x0106_0501,
            transition_layers: 3,
            params_v4_at: 99,
            ..SlicerInfo::default()
        };
        let b = s.to_bytes();
        assert_eq!(b.len(), SLICER_SIZE);
        assert_eq!(SlicerInfo::from_bytes(&b.try_into().unwrap()), s);
        assert_eq!(s.version_string(), "1.6.5.1");

        let v = ParamsV4 { bottom_retract_speed: 70.0, last_layer_index: 399, ..ParamsV4::default() };
        let b = v.to_bytes();
        assert_eq!(b.len(), PARAMS_V4_SIZE);
        assert_eq!(ParamsV4::from_bytes(&b.try_into().unwrap()), v);
    }
}
