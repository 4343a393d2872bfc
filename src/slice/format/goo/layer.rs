//! One layer's definition: the 66 bytes of exposure and motion before its image data.

use super::fields::{Get, Put};
use super::*;
use crate::job::PrintLayer;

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

    /// The printer layer `index` this definition describes (no mask).
    pub fn to_print(&self, index: u32) -> PrintLayer {
        PrintLayer {
            index,
            z_mm: self.z_mm,
            exposure_s: self.exposure_s,
            light_off_delay_s: self.off_time_s,
            lift_mm: self.lift_mm,
            lift_speed_mm_min: self.lift_speed,
            retract_speed_mm_min: self.retract_speed,
            pwm: self.pwm.min(255) as u8,
            mask: Vec::new(),
        }
    }

    pub(super) fn to_bytes(&self) -> [u8; LAYER_DEF_SIZE] {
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

    pub(super) fn from_bytes(b: &[u8; LAYER_DEF_SIZE]) -> Option<Self> {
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
