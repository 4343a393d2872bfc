//! The `.goo` header: every field of spec V1.2 in file order, with the two preview images.

use super::fields::{Get, Put};
use super::*;

/// Why bytes are not a `.goo` header.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum HeaderError {
    /// Fewer bytes than a header has.
    #[error("header is {0} bytes, a .goo header has {HEADER_SIZE}")]
    Short(usize),
    /// Not version "V3.0".
    #[error("version is {0:?}, expected \"V3.0\"")]
    Version(String),
    /// The magic tag is wrong.
    #[error("magic tag at byte 4 is not 07 00 00 00 44 4C 50 00")]
    Magic,
    /// A preview is not followed by its `0d 0a` delimiter.
    #[error("no 0d 0a after the {after} preview (byte {at})")]
    Delimiter {
        /// Which preview: "small" or "big".
        after: &'static str,
        /// Where the delimiter should be.
        at: usize,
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

impl GooHeader {
    /// The header's bytes, exactly `HEADER_SIZE` long.
    pub(crate) fn to_bytes(&self) -> Vec<u8> {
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
    pub(crate) fn from_bytes(b: &[u8]) -> Result<Self, HeaderError> {
        if b.len() < HEADER_SIZE {
            return Err(HeaderError::Short(b.len()));
        }
        if &b[0..4] != VERSION {
            return Err(HeaderError::Version(String::from_utf8_lossy(&b[0..4]).into_owned()));
        }
        if b[4..12] != MAGIC {
            return Err(HeaderError::Magic);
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
            return Err(HeaderError::Delimiter { after: "small", at: g.at - 2 });
        }
        h.big_preview = (0..BIG_PREVIEW * BIG_PREVIEW).map(|_| g.u16()).collect();
        if !g.delim() {
            return Err(HeaderError::Delimiter { after: "big", at: g.at - 2 });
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
