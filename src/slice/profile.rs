//! Printer profiles (display resolution, size, build height) and resin materials (exposure, motion).
//!
//! Built-ins cover common MSLA printers; a TOML config can override fields of a built-in
//! (`[profiles.saturn3-ultra] z_max_mm = 250`) or add new entries. A new entry either names every
//! field or starts from another with `base = "<key>"`. Inside `[profiles.*]` and `[materials.*]`
//! unknown keys are errors (with line and column); other top-level sections belong to other stages
//! of the same `lampshade.toml` and are left alone.

use super::format::{FileFormat, Format};
use serde::Deserialize;
use std::collections::BTreeMap;

/// Why profiles could not be loaded or a name not resolved.
#[derive(Debug, thiserror::Error)]
pub enum ProfileError {
    /// The TOML text is malformed or has an unknown/ill-typed key.
    #[error("line {line}, column {column}: {message}")]
    Toml {
        /// 1-based line of the offending text.
        line: usize,
        /// 1-based column.
        column: usize,
        /// What toml said.
        message: String,
    },
    /// A new entry lacks fields and names no `base`.
    #[error("[{table}.{key}] is new, so it needs `base = \"<existing>\"` or these fields: {missing}")]
    Incomplete {
        /// `profiles` or `materials`.
        table: &'static str,
        /// Entry key.
        key: String,
        /// Comma-separated missing field names.
        missing: String,
    },
    /// `base` names an entry that does not exist.
    #[error("[{table}.{key}] base = \"{base}\" is not a known entry")]
    UnknownBase {
        /// `profiles` or `materials`.
        table: &'static str,
        /// Entry key.
        key: String,
        /// The unknown base.
        base: String,
    },
    /// A value is out of its sensible range.
    #[error("[{table}.{key}] {field}: {reason}")]
    Invalid {
        /// `profiles` or `materials`.
        table: &'static str,
        /// Entry key.
        key: String,
        /// Field name.
        field: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// No printer or material of that name.
    #[error("no {kind} named `{name}` (known: {known})")]
    NotFound {
        /// `printer` or `material`.
        kind: &'static str,
        /// The name asked for.
        name: String,
        /// Comma-separated known keys.
        known: String,
    },
}

/// Declares a profile struct, its all-optional TOML patch, and how a patch applies. Fields under
/// `defaults` take their default in a new entry that does not name them.
macro_rules! patchable {
    ($(#[$sm:meta])* $name:ident, $patch:ident { $( $(#[$m:meta])* $f:ident : $t:ty ),* $(,)? }
        $(defaults { $( $(#[$dm:meta])* $df:ident : $dt:ty = $dv:expr ),* $(,)? })?) => {
        $(#[$sm])*
        #[derive(Clone, Debug, PartialEq, serde::Serialize)]
        pub struct $name { $( $(#[$m])* pub $f: $t, )* $($( $(#[$dm])* pub $df: $dt, )*)? }

        /// A TOML entry: any subset of the fields, optionally on top of `base`.
        #[derive(Clone, Debug, Default, Deserialize)]
        #[serde(deny_unknown_fields)]
        struct $patch {
            base: Option<String>,
            $( $f: Option<$t>, )*
            $($( $df: Option<$dt>, )*)?
        }

        impl $patch {
            /// Overwrite the fields this patch sets.
            fn apply(&self, target: &mut $name) {
                $( if let Some(v) = &self.$f { target.$f = v.clone(); } )*
                $($( if let Some(v) = &self.$df { target.$df = v.clone(); } )*)?
            }
            /// Build a complete entry from this patch alone, or the names of the missing fields.
            fn build(&self) -> Result<$name, Vec<&'static str>> {
                let mut missing: Vec<&'static str> = Vec::new();
                $( if self.$f.is_none() { missing.push(stringify!($f)); } )*
                if !missing.is_empty() {
                    return Err(missing);
                }
                Ok($name {
                    $( $f: self.$f.clone().unwrap(), )*
                    $($( $df: self.$df.clone().unwrap_or_else(|| $dv), )*)?
                })
            }
        }
    };
}

patchable! {
    /// An MSLA printer: its LCD mask and build volume.
    PrinterProfile, PrinterPatch {
        /// Human-readable model name.
        name: String,
        /// Display resolution in pixels (x, y).
        resolution_px: [u32; 2],
        /// Active display area in mm (x, y).
        display_mm: [f64; 2],
        /// Usable build height, mm.
        z_max_mm: f64,
        /// Mirror each layer image left to right. Unmirrored, an image is the layer's section seen
        /// from above (plate +x to the right, +y at the top row); a panel that shows the image as it
        /// reads from above prints that mirrored, because the part grows downwards from the plate and
        /// is turned over when taken off. Written to the `.goo` header's X mirror flag.
        mirror_x: bool,
        /// Mirror each layer image top to bottom (written to the `.goo` header's Y mirror flag).
        mirror_y: bool,
    }
    defaults {
        /// The job file format the printer opens.
        format: Format = Format::Goo,
        /// The format's layout version, where it has several (`.ctb` 3 or 4); its default if unset.
        format_version: Option<u32> = None,
    }
}

patchable! {
    /// A resin and how to expose and move for it.
    Material, MaterialPatch {
        /// Human-readable resin name.
        name: String,
        /// Default layer height, mm.
        layer_height_mm: f64,
        /// Exposure of normal layers, s.
        exposure_s: f64,
        /// Number of bottom (burn-in) layers.
        bottom_layers: u32,
        /// Exposure of bottom layers, s.
        bottom_exposure_s: f64,
        /// Layers after the bottom whose exposure steps linearly down to `exposure_s`.
        transition_layers: u32,
        /// Lift distance of normal layers, mm.
        lift_mm: f64,
        /// Lift speed of normal layers, mm/min.
        lift_speed_mm_min: f64,
        /// Lift distance of bottom layers, mm.
        bottom_lift_mm: f64,
        /// Lift speed of bottom layers, mm/min.
        bottom_lift_speed_mm_min: f64,
        /// Retract speed of normal layers, mm/min.
        retract_speed_mm_min: f64,
        /// Retract speed of bottom layers, mm/min.
        bottom_retract_speed_mm_min: f64,
        /// Wait with the light off before exposing, s.
        light_off_delay_s: f64,
        /// Light-off delay of bottom layers, s.
        bottom_light_off_delay_s: f64,
        /// UV power of normal layers, 0..=255.
        pwm: u8,
        /// UV power of bottom layers, 0..=255.
        bottom_pwm: u8,
        /// Cured resin density, g/ml (for the weight estimate).
        density_g_ml: f64,
        /// Resin price per litre (for the cost estimate).
        price_per_litre: f64,
    }
}

impl PrinterProfile {
    /// Pixel pitch (mm per pixel) in x and y.
    pub fn pitch_mm(&self) -> [f64; 2] {
        [self.display_mm[0] / self.resolution_px[0] as f64, self.display_mm[1] / self.resolution_px[1] as f64]
    }

    /// The file format and version this printer's jobs are written in.
    pub fn file_format(&self) -> FileFormat {
        match self.format_version {
            Some(version) => FileFormat { format: self.format, version },
            None => FileFormat::new(self.format),
        }
    }

    fn validate(&self, key: &str) -> Result<(), ProfileError> {
        let bad = |field, reason: &str| {
            Err(ProfileError::Invalid { table: "profiles", key: key.into(), field, reason: reason.into() })
        };
        let [w, h] = self.resolution_px;
        if w == 0 || h == 0 || w > u16::MAX as u32 || h > u16::MAX as u32 {
            return bad(
                "resolution_px",
                "each side must be 1..=65535 pixels (the .goo header holds 16 bits)",
            );
        }
        if !(self.display_mm.iter().all(|&d| d.is_finite() && d > 0.0 && d < 2000.0)) {
            return bad("display_mm", "each side must be a positive size in mm below 2000");
        }
        if !(self.z_max_mm.is_finite() && self.z_max_mm > 0.0 && self.z_max_mm < 5000.0) {
            return bad("z_max_mm", "must be a positive height in mm");
        }
        if let Some(v) = self.format_version {
            if !self.format.versions().contains(&v) {
                return bad(
                    "format_version",
                    &format!("{} has versions {:?}, not {v}", self.format, self.format.versions()),
                );
            }
        }
        Ok(())
    }
}

impl Material {
    /// Exposure of layer `index` (0-based): bottom, then a linear transition, then normal.
    pub(crate) fn exposure_for_layer(&self, index: u32) -> f64 {
        if index < self.bottom_layers {
            return self.bottom_exposure_s;
        }
        let j = index - self.bottom_layers;
        if j < self.transition_layers {
            // Step evenly from bottom to normal so neither end repeats: j = 0 is one step below bottom.
            let t = (j + 1) as f64 / (self.transition_layers + 1) as f64;
            return self.bottom_exposure_s + (self.exposure_s - self.bottom_exposure_s) * t;
        }
        self.exposure_s
    }

    /// Whether layer `index` uses the bottom motion and power settings.
    pub(crate) fn is_bottom_layer(&self, index: u32) -> bool {
        index < self.bottom_layers
    }

    fn validate(&self, key: &str) -> Result<(), ProfileError> {
        let check = |field: &'static str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && v >= lo && v <= hi {
                Ok(())
            } else {
                Err(ProfileError::Invalid {
                    table: "materials",
                    key: key.into(),
                    field,
                    reason: format!("{v} is outside {lo}..={hi}"),
                })
            }
        };
        check("layer_height_mm", self.layer_height_mm, 0.005, 0.5)?;
        check("exposure_s", self.exposure_s, 0.05, 600.0)?;
        check("bottom_exposure_s", self.bottom_exposure_s, 0.05, 600.0)?;
        check("bottom_layers", self.bottom_layers as f64, 0.0, 1000.0)?;
        check("transition_layers", self.transition_layers as f64, 0.0, 1000.0)?;
        check("lift_mm", self.lift_mm, 0.0, 100.0)?;
        check("bottom_lift_mm", self.bottom_lift_mm, 0.0, 100.0)?;
        check("lift_speed_mm_min", self.lift_speed_mm_min, 1.0, 10000.0)?;
        check("bottom_lift_speed_mm_min", self.bottom_lift_speed_mm_min, 1.0, 10000.0)?;
        check("retract_speed_mm_min", self.retract_speed_mm_min, 1.0, 10000.0)?;
        check("bottom_retract_speed_mm_min", self.bottom_retract_speed_mm_min, 1.0, 10000.0)?;
        check("light_off_delay_s", self.light_off_delay_s, 0.0, 600.0)?;
        check("bottom_light_off_delay_s", self.bottom_light_off_delay_s, 0.0, 600.0)?;
        check("density_g_ml", self.density_g_ml, 0.1, 10.0)?;
        check("price_per_litre", self.price_per_litre, 0.0, 1e6)?;
        Ok(())
    }
}

/// Every printer profile and material known, by key (`saturn3-ultra`, `standard`, …).
#[derive(Clone, Debug, PartialEq)]
pub struct Profiles {
    /// Printer profiles by key.
    pub printers: BTreeMap<String, PrinterProfile>,
    /// Materials by key.
    pub materials: BTreeMap<String, Material>,
}

/// The material used when none is named.
pub const DEFAULT_MATERIAL: &str = "standard";

impl Profiles {
    /// The built-in printers and materials.
    pub fn builtin() -> Self {
        // Every built-in printer's panel shows an image as it reads from above the panel, so each
        // needs one mirror: UVtools' printer table (UVtools.Core/Printer/Machine.cs) marks all of
        // them `FlipDirection.Horizontally`, from the `display_mirror_x = 1, display_mirror_y = 0`
        // of the PrusaSlicer profiles it ships (PrusaSlicer/printer/Elegoo Saturn 3 Ultra.ini, …),
        // and UVtools writes that as the `.goo` X mirror flag. See the README, slice section.
        let printer = |name: &str, res: [u32; 2], mm: [f64; 2], z: f64| PrinterProfile {
            name: name.into(),
            resolution_px: res,
            display_mm: mm,
            z_max_mm: z,
            mirror_x: true,
            mirror_y: false,
            format: Format::Goo,
            format_version: None,
        };
        let mut printers = BTreeMap::new();
        printers.insert(
            "saturn3-ultra".into(),
            printer("Elegoo Saturn 3 Ultra", [11520, 5120], [218.88, 122.88], 260.0),
        );
        printers.insert(
            "mars4-ultra".into(),
            printer("Elegoo Mars 4 Ultra", [8520, 4320], [153.36, 77.76], 165.0),
        );
        printers.insert(
            "photon-mono-m5s".into(),
            printer("Anycubic Photon Mono M5s", [11520, 5120], [218.88, 122.88], 200.0),
        );
        // Elegoo's 6K Jupiter panel: 5448 × 3064 pixels at a 51 µm pitch, 277.848 × 156.264 mm,
        // Z 300 mm. Sources: Elegoo's open hardware repository for the Jupiter (github.com/
        // elegooofficial/Jupiter, "ELEGOO Jupiter 6k mono LCD"), UVtools' table (Machine.cs, "Elegoo
        // Jupiter", 5448, 3064, 277.848, 156.264, 300) and its PrusaSlicer profile "Elegoo
        // Jupiter.ini" (display_pixels_x/y, display_width/height). The Jupiter SE is sold with the
        // same 6K panel and build volume; Elegoo's own product page was not among the stored sources.
        printers.insert(
            "jupiter-se".into(),
            printer("Elegoo Jupiter SE", [5448, 3064], [277.848, 156.264], 300.0),
        );
        // A 4K class machine: 3840 × 2400 at a 50 µm pitch (the panel of UVtools' "Elegoo Saturn",
        // also mirrored in x, as nearly every ChiTu-board printer in that table is).
        printers.insert("generic-4k".into(), printer("Generic 4K MSLA", [3840, 2400], [192.0, 120.0], 200.0));

        let standard = Material {
            name: "Standard photopolymer resin".into(),
            layer_height_mm: 0.05,
            exposure_s: 2.5,
            bottom_layers: 5,
            bottom_exposure_s: 30.0,
            transition_layers: 4,
            lift_mm: 5.0,
            lift_speed_mm_min: 180.0,
            bottom_lift_mm: 8.0,
            bottom_lift_speed_mm_min: 60.0,
            retract_speed_mm_min: 210.0,
            bottom_retract_speed_mm_min: 120.0,
            light_off_delay_s: 0.5,
            bottom_light_off_delay_s: 1.0,
            pwm: 255,
            bottom_pwm: 255,
            density_g_ml: 1.10,
            price_per_litre: 30.0,
        };
        let mut materials = BTreeMap::new();
        materials.insert(
            "abs-like".into(),
            Material {
                name: "ABS-like resin".into(),
                exposure_s: 3.0,
                bottom_exposure_s: 35.0,
                ..standard.clone()
            },
        );
        materials.insert(
            "water-washable".into(),
            Material {
                name: "Water-washable resin".into(),
                exposure_s: 2.8,
                bottom_exposure_s: 32.0,
                density_g_ml: 1.12,
                ..standard.clone()
            },
        );
        // Lithophanes want an even, translucent white that carries grey well: a little longer exposure.
        materials.insert(
            "translucent-white".into(),
            Material {
                name: "Translucent white resin".into(),
                exposure_s: 3.2,
                bottom_exposure_s: 35.0,
                transition_layers: 6,
                ..standard.clone()
            },
        );
        materials.insert(DEFAULT_MATERIAL.into(), standard);
        Profiles { printers, materials }
    }

    /// The printer profile with key `name`.
    pub fn printer(&self, name: &str) -> Result<&PrinterProfile, ProfileError> {
        self.printers.get(name).ok_or_else(|| ProfileError::NotFound {
            kind: "printer",
            name: name.into(),
            known: self.printers.keys().cloned().collect::<Vec<_>>().join(", "),
        })
    }

    /// The material with key `name`.
    pub fn material(&self, name: &str) -> Result<&Material, ProfileError> {
        self.materials.get(name).ok_or_else(|| ProfileError::NotFound {
            kind: "material",
            name: name.into(),
            known: self.materials.keys().cloned().collect::<Vec<_>>().join(", "),
        })
    }
}

/// The part of a config file the slicer reads; other top-level keys belong to other stages.
#[derive(Debug, Default, Deserialize)]
struct ProfilesToml {
    #[serde(default)]
    profiles: BTreeMap<String, PrinterPatch>,
    #[serde(default)]
    materials: BTreeMap<String, MaterialPatch>,
}

/// Built-in profiles, overridden and extended by the `[profiles.*]` / `[materials.*]` of `toml_text`.
pub fn load_profiles(toml_text: Option<&str>) -> Result<Profiles, ProfileError> {
    let mut all = Profiles::builtin();
    let Some(text) = toml_text else { return Ok(all) };
    let parsed: ProfilesToml = toml::from_str(text).map_err(|e| {
        let (line, column) = line_column(text, e.span().map_or(0, |s| s.start));
        ProfileError::Toml { line, column, message: e.message().trim().to_string() }
    })?;
    merge(
        &mut all.printers,
        parsed.profiles,
        "profiles",
        |p, t| p.apply(t),
        |p| p.build(),
        |p| p.base.clone(),
    )?;
    merge(
        &mut all.materials,
        parsed.materials,
        "materials",
        |p, t| p.apply(t),
        |p| p.build(),
        |p| p.base.clone(),
    )?;
    for (k, p) in &all.printers {
        p.validate(k)?;
    }
    for (k, m) in &all.materials {
        m.validate(k)?;
    }
    Ok(all)
}

/// Apply patches to a table: existing keys are overridden, new keys built from `base` or from scratch.
fn merge<T: Clone, P>(
    table: &mut BTreeMap<String, T>,
    patches: BTreeMap<String, P>,
    name: &'static str,
    apply: impl Fn(&P, &mut T),
    build: impl Fn(&P) -> Result<T, Vec<&'static str>>,
    base: impl Fn(&P) -> Option<String>,
) -> Result<(), ProfileError> {
    for (key, patch) in patches {
        let start = match (base(&patch), table.get(&key)) {
            (Some(b), _) => Some(table.get(&b).cloned().ok_or_else(|| ProfileError::UnknownBase {
                table: name,
                key: key.clone(),
                base: b.clone(),
            })?),
            (None, existing) => existing.cloned(),
        };
        let entry = match start {
            Some(mut t) => {
                apply(&patch, &mut t);
                t
            }
            None => build(&patch).map_err(|missing| ProfileError::Incomplete {
                table: name,
                key: key.clone(),
                missing: missing.join(", "),
            })?,
        };
        table.insert(key, entry);
    }
    Ok(())
}

/// 1-based line and column of byte `offset` in `text`.
fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, column)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtins_have_the_documented_displays() {
        let p = Profiles::builtin();
        let s = p.printer("saturn3-ultra").unwrap();
        assert_eq!(s.resolution_px, [11520, 5120]);
        assert!((s.pitch_mm()[0] - 0.019).abs() < 1e-12 && (s.pitch_mm()[1] - 0.024).abs() < 1e-12);
        assert_eq!(p.printer("mars4-ultra").unwrap().display_mm, [153.36, 77.76]);
        assert_eq!(p.printer("photon-mono-m5s").unwrap().z_max_mm, 200.0);
        assert!(p.printers.values().all(|q| q.mirror_x && !q.mirror_y), "every built-in panel mirrors x");
        for (k, m) in &p.materials {
            m.validate(k).unwrap();
        }
        assert!(p.material(DEFAULT_MATERIAL).is_ok());
    }

    #[test]
    fn jupiter_se_resolution_and_pitch_multiply_out_to_its_plate() {
        let j = Profiles::builtin().printer("jupiter-se").unwrap().clone();
        // The maker's figures: 5448 × 3064 pixels of 51 µm on a 277.85 × 156.26 mm plate, Z 300.
        assert_eq!(j.resolution_px, [5448, 3064]);
        for k in 0..2 {
            assert!((j.pitch_mm()[k] - 0.051).abs() < 1e-12, "pitch {:?}", j.pitch_mm());
            assert!((j.resolution_px[k] as f64 * 0.051 - j.display_mm[k]).abs() < 1e-9);
        }
        assert!((j.display_mm[0] - 277.85).abs() < 0.005 && (j.display_mm[1] - 156.26).abs() < 0.005);
        assert_eq!(j.z_max_mm, 300.0);
    }

    #[test]
    fn toml_overrides_a_field_and_adds_entries() {
        let text = r#"
[spool]
root = "/srv/farm"

[profiles.saturn3-ultra]
z_max_mm = 250.0
mirror_x = false
mirror_y = true

[profiles.big]
base = "saturn3-ultra"
name = "Big one"
display_mm = [300.0, 200.0]

[materials.standard]
exposure_s = 2.0

[materials.mine]
base = "standard"
bottom_layers = 8
"#;
        let p = load_profiles(Some(text)).unwrap();
        assert_eq!(p.printer("saturn3-ultra").unwrap().z_max_mm, 250.0);
        assert_eq!(p.printer("saturn3-ultra").unwrap().resolution_px, [11520, 5120]);
        let s = p.printer("saturn3-ultra").unwrap();
        assert!(!s.mirror_x && s.mirror_y, "the panel orientation is overridable");
        assert!(p.printer("big").unwrap().mirror_x, "a new entry inherits its base's orientation");
        assert_eq!(p.printer("big").unwrap().display_mm, [300.0, 200.0]);
        assert_eq!(p.material("standard").unwrap().exposure_s, 2.0);
        let mine = p.material("mine").unwrap();
        assert_eq!((mine.bottom_layers, mine.exposure_s), (8, 2.5), "base is the built-in, not the override");
    }

    #[test]
    fn unknown_keys_are_rejected_with_line_and_column() {
        let text = "[materials.standard]\nexposure_s = 2.0\nexposure = 3.0\n";
        let e = load_profiles(Some(text)).unwrap_err();
        match &e {
            ProfileError::Toml { line, column, message } => {
                assert_eq!((*line, *column), (3, 1), "{e}");
                assert!(message.contains("exposure"), "{e}");
            }
            other => panic!("wrong error {other}"),
        }
    }

    #[test]
    fn new_entries_need_a_base_or_every_field_and_values_are_checked() {
        let e = load_profiles(Some("[materials.x]\nexposure_s = 2.0\n")).unwrap_err().to_string();
        assert!(e.contains("[materials.x]") && e.contains("layer_height_mm"), "{e}");
        let e = load_profiles(Some("[materials.x]\nbase = \"nope\"\n")).unwrap_err().to_string();
        assert!(e.contains("nope"), "{e}");
        let e =
            load_profiles(Some("[materials.standard]\nlayer_height_mm = -1.0\n")).unwrap_err().to_string();
        assert!(e.contains("layer_height_mm"), "{e}");
        let e = load_profiles(Some("[profiles.generic-4k]\nresolution_px = [70000, 10]\n")).unwrap_err();
        assert!(e.to_string().contains("resolution_px"), "{e}");
    }

    #[test]
    fn exposures_step_from_bottom_through_transition_to_normal() {
        let m = Profiles::builtin().material("standard").unwrap().clone();
        let m = Material {
            bottom_layers: 3,
            transition_layers: 3,
            bottom_exposure_s: 30.0,
            exposure_s: 2.0,
            ..m
        };
        let e: Vec<f64> = (0..8).map(|i| m.exposure_for_layer(i)).collect();
        assert_eq!(&e[..3], &[30.0, 30.0, 30.0]);
        assert_eq!(&e[3..6], &[23.0, 16.0, 9.0]);
        assert_eq!(&e[6..], &[2.0, 2.0]);
    }
}
