//! A layer's records: its 36-byte layer table entry and (v3 and later `.ctb`) the 84-byte extended
//! record before its data, which repeats the entry and adds the layer's motion and light.

use super::fields::{Get, Put};
use super::*;

/// Files are paged in 4 GiB: a layer's offset is its page number × 2³² plus its address.
const PAGE: u64 = 1 << 32;

/// One layer table entry (36 bytes).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LayerDef {
    /// Platform height of the layer, mm (its top in `.ctb` / `.cbddlp`; a `.photon` stores its bottom).
    pub z_mm: f32,
    /// Exposure, s.
    pub exposure_s: f32,
    /// Light-off delay, s.
    pub light_off_s: f32,
    /// Offset of the layer's data in the file.
    pub data_at: u64,
    /// Length of the layer's data, bytes.
    pub data_len: u32,
    /// Bytes of records describing the layer (36, or 84 with an extended record).
    pub table_size: u32,
}

impl LayerDef {
    pub(super) fn to_bytes(self) -> [u8; LAYER_DEF_SIZE] {
        let mut p = Put::with_capacity(LAYER_DEF_SIZE);
        p.f32(self.z_mm);
        p.f32(self.exposure_s);
        p.f32(self.light_off_s);
        p.u32((self.data_at % PAGE) as u32);
        p.u32(self.data_len);
        p.u32((self.data_at / PAGE) as u32);
        p.u32(self.table_size);
        p.zeros(8);
        p.0.try_into().unwrap()
    }

    pub(super) fn from_bytes(b: &[u8]) -> LayerDef {
        let mut g = Get::new(&b[..LAYER_DEF_SIZE]);
        let (z_mm, exposure_s, light_off_s) = (g.f32(), g.f32(), g.f32());
        let (addr, data_len, page) = (g.u32(), g.u32(), g.u32());
        LayerDef {
            z_mm,
            exposure_s,
            light_off_s,
            data_at: page as u64 * PAGE + addr as u64,
            data_len,
            table_size: g.u32(),
        }
    }
}

/// The extended record before a v3+ `.ctb` layer's data (84 bytes).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[allow(missing_docs)] // Field names follow UVtools' `LayerDefEx`.
pub struct LayerDefEx {
    /// A copy of the layer's table entry.
    pub def: LayerDef,
    /// This record and the layer's data together, bytes.
    pub total_size: u32,
    /// Total lift distance (in v4 both stages).
    pub lift_mm: f32,
    pub lift_speed: f32,
    pub lift2_mm: f32,
    pub lift_speed2: f32,
    pub retract_speed: f32,
    pub retract2_mm: f32,
    pub retract_speed2: f32,
    pub rest_before_lift_s: f32,
    pub rest_after_lift_s: f32,
    pub rest_after_retract_s: f32,
    pub pwm: f32,
}

impl LayerDefEx {
    pub(super) fn to_bytes(self) -> [u8; LAYER_DEF_EX_SIZE] {
        let mut p = Put::with_capacity(LAYER_DEF_EX_SIZE);
        p.0.extend_from_slice(&self.def.to_bytes());
        p.u32(self.total_size);
        for v in [
            self.lift_mm,
            self.lift_speed,
            self.lift2_mm,
            self.lift_speed2,
            self.retract_speed,
            self.retract2_mm,
            self.retract_speed2,
            self.rest_before_lift_s,
            self.rest_after_lift_s,
            self.rest_after_retract_s,
            self.pwm,
        ] {
            p.f32(v);
        }
        p.0.try_into().unwrap()
    }

    pub(super) fn from_bytes(b: &[u8; LAYER_DEF_EX_SIZE]) -> LayerDefEx {
        let def = LayerDef::from_bytes(b);
        let mut g = Get::new(b);
        g.skip(LAYER_DEF_SIZE);
        LayerDefEx {
            def,
            total_size: g.u32(),
            lift_mm: g.f32(),
            lift_speed: g.f32(),
            lift2_mm: g.f32(),
            lift_speed2: g.f32(),
            retract_speed: g.f32(),
            retract2_mm: g.f32(),
            retract_speed2: g.f32(),
            rest_before_lift_s: g.f32(),
            rest_after_lift_s: g.f32(),
            rest_after_retract_s: g.f32(),
            pwm: g.f32(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_round_trip_and_page_offsets_past_4_gib() {
        let d = LayerDef {
            z_mm: 0.05,
            exposure_s: 60.0,
            light_off_s: 1.5,
            data_at: 3 * PAGE + 24_571,
            data_len: 1701,
            table_size: 84,
        };
        let b = d.to_bytes();
        assert_eq!(&b[12..16], &24_571u32.to_le_bytes());
        assert_eq!(&b[20..24], &3u32.to_le_bytes());
        assert_eq!(LayerDef::from_bytes(&b), d);
        let e = LayerDefEx {
            def: d,
            total_size: 1785,
            lift_mm: 5.0,
            retract_speed: 150.0,
            pwm: 255.0,
            ..LayerDefEx::default()
        };
        assert_eq!(LayerDefEx::from_bytes(&e.to_bytes()), e);
    }
}
