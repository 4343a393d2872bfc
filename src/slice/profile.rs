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
    /// A value is out of its sensible range, at a place in the config text.
    #[error("line {line}, column {column}: [{table}.{key}] {field}: {reason}")]
    InvalidAt {
        /// 1-based line of the offending value.
        line: usize,
        /// 1-based column.
        column: usize,
        /// `profiles` or `materials`.
        table: &'static str,
        /// Entry key.
        key: String,
        /// Field name.
        field: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// A printer known by name that nothing is sliced for (see [`REFUSED_PRINTERS`]).
    #[error("{name} (`{key}`) is refused: {reason}. Instead: {instead}")]
    Refused {
        /// The printer's key.
        key: String,
        /// Its model name.
        name: String,
        /// Why no job is written for it.
        reason: String,
        /// What works instead.
        instead: String,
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

/// A printer known by name that no job is written for: its firmware reads only a file format this
/// project must not write. Kept apart from [`PrinterProfile`]s so that nothing can slice for it.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct RefusedPrinter {
    /// Key, as a profile's would be (`saturn2`).
    pub key: &'static str,
    /// Human-readable model name.
    pub name: &'static str,
    /// Display resolution in pixels (x, y), where known.
    pub resolution_px: Option<[u32; 2]>,
    /// Active display area in mm (x, y), where known.
    pub display_mm: Option<[f64; 2]>,
    /// Usable build height, mm, where known.
    pub z_max_mm: Option<f64>,
    /// The file its firmware reads, in a few words (`encrypted .ctb`).
    pub needs: &'static str,
    /// Why no job is written for it.
    pub reason: &'static str,
    /// What works instead.
    pub instead: &'static str,
}

impl RefusedPrinter {
    /// The error that names this printer, why it is refused and what works instead.
    pub fn error(&self) -> ProfileError {
        ProfileError::Refused {
            key: self.key.into(),
            name: self.name.into(),
            reason: self.reason.into(),
            instead: self.instead.into(),
        }
    }
}

const ENCRYPTED_CTB: &str = "its firmware reads only encrypted .ctb (v5, AES-encrypted and signed), \
    whose files carry CBD Technology's notice forbidding decrypting or reverse engineering the format, \
    so it is not built here without a legal decision (../shared/specs/printer-formats.md §2)";
const UNCONFIRMED_CTB: &str = "UVtools' profiles say encrypted .ctb; .goo acceptance unconfirmed. \
    Encrypted .ctb (v5, AES-encrypted and signed) files carry CBD Technology's notice forbidding \
    decrypting or reverse engineering the format, so it is not built here without a legal decision \
    (../shared/specs/printer-formats.md §2)";
const DRIVE_DIRECTLY: &str = "drive the panel directly: the `direct` driver (src/printer/direct/; \
    README, \"direct\") shows each mask on the LCD through a framebuffer of this host and moves Z and \
    switches the light by G-code to a Marlin or Klipper board, so the printer's own firmware and file \
    format are not used";
const SDCP_IF_GOO: &str = "if the printer takes .goo, the SDCP route: `driver = \"sdcp\"` (README, \
    \"Network printers\") with a .goo profile of the same panel (saturn3-ultra for the 11520 × 5120 \
    panel, mars4-ultra for the 8520 × 4320 one, or a [profiles.*] entry); else drive the panel directly \
    with the `direct` driver (src/printer/direct/)";

/// Printers whose firmware reads only encrypted `.ctb`: known by name and refused, never sliced for.
///
/// Models and figures from UVtools' PrusaSlicer profiles (sn4k3/UVtools PrusaSlicer/printer/<name>.ini,
/// all FILEFORMAT_ENCRYPTED.CTB; the Mars 3 Pro, which has no profile, from its row of
/// UVtools.Core/Printer/Machine.cs) and ../shared/specs/printer-formats.md §1.
pub const REFUSED_PRINTERS: &[RefusedPrinter] = &[
    refused("mars3", "Elegoo Mars 3", [4098, 2560], [143.43, 89.6], 175.0, ENCRYPTED_CTB, DRIVE_DIRECTLY),
    refused(
        "mars3-pro",
        "Elegoo Mars 3 Pro",
        [4098, 2560],
        [143.43, 89.6],
        175.0,
        ENCRYPTED_CTB,
        DRIVE_DIRECTLY,
    ),
    refused(
        "saturn-s",
        "Elegoo Saturn S",
        [4098, 2560],
        [196.704, 122.88],
        210.0,
        ENCRYPTED_CTB,
        DRIVE_DIRECTLY,
    ),
    refused(
        "saturn2",
        "Elegoo Saturn 2",
        [7680, 4320],
        [218.88, 123.12],
        250.0,
        ENCRYPTED_CTB,
        DRIVE_DIRECTLY,
    ),
    refused(
        "saturn-8k",
        "Elegoo Saturn 8K",
        [7680, 4320],
        [218.88, 123.12],
        210.0,
        ENCRYPTED_CTB,
        DRIVE_DIRECTLY,
    ),
    refused(
        "jupiter",
        "Elegoo Jupiter",
        [5448, 3064],
        [277.848, 156.264],
        300.0,
        ENCRYPTED_CTB,
        DRIVE_DIRECTLY,
    ),
    refused(
        "saturn4-ultra",
        "Elegoo Saturn 4 Ultra",
        [11520, 5120],
        [218.88, 122.88],
        220.0,
        UNCONFIRMED_CTB,
        SDCP_IF_GOO,
    ),
    refused(
        "saturn4-ultra-16k",
        "Elegoo Saturn 4 Ultra 16K",
        [15120, 6230],
        [211.68, 118.37],
        220.0,
        UNCONFIRMED_CTB,
        SDCP_IF_GOO,
    ),
    refused(
        "mars5-ultra",
        "Elegoo Mars 5 Ultra",
        [8520, 4320],
        [153.36, 77.76],
        165.0,
        UNCONFIRMED_CTB,
        SDCP_IF_GOO,
    ),
    refused(
        "sonic-mini-8k",
        "Phrozen Sonic Mini 8K",
        [7500, 3240],
        [165.0, 71.28],
        180.0,
        ENCRYPTED_CTB,
        DRIVE_DIRECTLY,
    ),
    refused(
        "sonic-mighty-8k",
        "Phrozen Sonic Mighty 8K",
        [7680, 4320],
        [218.88, 123.12],
        235.0,
        ENCRYPTED_CTB,
        DRIVE_DIRECTLY,
    ),
    refused(
        "sonic-mega-8k",
        "Phrozen Sonic Mega 8K",
        [7680, 4320],
        [330.24, 185.76],
        400.0,
        ENCRYPTED_CTB,
        DRIVE_DIRECTLY,
    ),
    refused(
        "sonic-mighty-revo",
        "Phrozen Sonic Mighty Revo",
        [13320, 5120],
        [223.776, 126.976],
        235.0,
        ENCRYPTED_CTB,
        DRIVE_DIRECTLY,
    ),
];

/// One [`REFUSED_PRINTERS`] entry whose panel and height are known.
const fn refused(
    key: &'static str,
    name: &'static str,
    res: [u32; 2],
    mm: [f64; 2],
    z: f64,
    reason: &'static str,
    instead: &'static str,
) -> RefusedPrinter {
    RefusedPrinter {
        key,
        name,
        resolution_px: Some(res),
        display_mm: Some(mm),
        z_max_mm: Some(z),
        needs: "encrypted .ctb",
        reason,
        instead,
    }
}

/// The refused printer with key `key`, if it is one.
pub fn refused_printer(key: &str) -> Option<&'static RefusedPrinter> {
    REFUSED_PRINTERS.iter().find(|r| r.key == key)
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
        //
        // Unless a group says otherwise, the numbers are those of UVtools' PrusaSlicer profile named
        // in the comment (sn4k3/UVtools PrusaSlicer/printer/<name>.ini: display_pixels_x/y,
        // display_width/height, max_print_height, display_mirror_x/y, and the format from its
        // FILEFORMAT_* / FILEVERSION_* notes), which agree with the same model's row of Machine.cs
        // where it has one. Formats and versions are those of ../shared/specs/printer-formats.md §1.
        let printer =
            |name: &str, res: [u32; 2], mm: [f64; 2], z: f64, (format, version): (Format, Option<u32>)| {
                PrinterProfile {
                    name: name.into(),
                    resolution_px: res,
                    display_mm: mm,
                    z_max_mm: z,
                    mirror_x: true,
                    mirror_y: false,
                    format,
                    format_version: version,
                }
            };
        let goo = (Format::Goo, None);
        // ChiTu boards read `.ctb` v3 and v4 (printer-formats.md §1); the version is the profile's
        // FILEVERSION_ note, v3 where it names none (Elegoo Mars.ini: "FILEFORMAT_CTB" alone).
        let ctb3 = (Format::Ctb, Some(3));
        let ctb4 = (Format::Ctb, Some(4));
        let table = [
            // Elegoo, ChiTu board, `.ctb`: "Elegoo Mars.ini" (no version: v3), "Elegoo Mars C.ini"
            // (v3), "Elegoo Mars 2.ini" and "Elegoo Mars 2 Pro.ini" (v4), "Elegoo Saturn.ini" (v3).
            ("mars", printer("Elegoo Mars", [1440, 2560], [68.04, 120.96], 150.0, ctb3)),
            ("mars-c", printer("Elegoo Mars C", [1440, 2560], [68.04, 120.96], 150.0, ctb3)),
            ("mars2", printer("Elegoo Mars 2", [1620, 2560], [82.62, 130.56], 150.0, ctb4)),
            ("mars2-pro", printer("Elegoo Mars 2 Pro", [1620, 2560], [82.62, 130.56], 160.0, ctb4)),
            ("saturn", printer("Elegoo Saturn", [3840, 2400], [192.0, 120.0], 200.0, ctb3)),
            // Elegoo, `.goo`: "Elegoo Mars 4.ini", "… Mars 4 Max.ini", "… Mars 4 DLP.ini", "… Mars 4
            // Ultra.ini", "… Mars 5.ini", "… Saturn 3.ini", "… Saturn 3 Ultra.ini", "… Saturn 4.ini",
            // all FILEFORMAT_GOO. For the Mars 4 DLP, Machine.cs has 4098 × 2560 on the same
            // 132.8 × 74.7 mm (non-square 32.4 × 29.2 µm pixels); the .ini's 2560 × 1440 at a square
            // 51.875 µm is taken.
            ("mars4", printer("Elegoo Mars 4", [8520, 4320], [153.36, 77.76], 175.0, goo)),
            ("mars4-max", printer("Elegoo Mars 4 Max", [5760, 3600], [195.84, 122.4], 150.0, goo)),
            ("mars4-dlp", printer("Elegoo Mars 4 DLP", [2560, 1440], [132.8, 74.7], 150.0, goo)),
            ("mars4-ultra", printer("Elegoo Mars 4 Ultra", [8520, 4320], [153.36, 77.76], 165.0, goo)),
            ("mars5", printer("Elegoo Mars 5", [4098, 2560], [143.43, 89.6], 150.0, goo)),
            ("saturn3", printer("Elegoo Saturn 3", [11520, 5120], [218.88, 122.88], 250.0, goo)),
            ("saturn3-ultra", printer("Elegoo Saturn 3 Ultra", [11520, 5120], [218.88, 122.88], 260.0, goo)),
            ("saturn4", printer("Elegoo Saturn 4", [11520, 5120], [218.88, 122.88], 220.0, goo)),
            // Elegoo's 6K Jupiter panel: 5448 × 3064 pixels at a 51 µm pitch, 277.848 × 156.264 mm,
            // Z 300 mm. Sources: Elegoo's open hardware repository for the Jupiter (github.com/
            // elegooofficial/Jupiter, "ELEGOO Jupiter 6k mono LCD"), UVtools' table (Machine.cs,
            // "Elegoo Jupiter", 5448, 3064, 277.848, 156.264, 300) and its PrusaSlicer profile "Elegoo
            // Jupiter.ini" (display_pixels_x/y, display_width/height). The Jupiter SE is sold with the
            // same 6K panel and build volume and reads `.goo` (printer-formats.md §1); Elegoo's own
            // product page was not among the stored sources, and UVtools has no Jupiter SE profile.
            ("jupiter-se", printer("Elegoo Jupiter SE", [5448, 3064], [277.848, 156.264], 300.0, goo)),
            // Phrozen: "Phrozen Sonic Mini 4K.ini", "… Sonic Mighty 4K.ini" (`.ctb` v3), "… Sonic
            // Mini 8K S.ini" (FILEFORMAT_GOO: the `.goo` layout, which UVtools' GooFile.cs writes
            // under the printer's own extension, "prz", "Phrozen Sonic Mini 8K S (PRZ)").
            ("sonic-mini-4k", printer("Phrozen Sonic Mini 4K", [3840, 2160], [134.4, 75.6], 130.0, ctb3)),
            (
                "sonic-mighty-4k",
                printer("Phrozen Sonic Mighty 4K", [3840, 2400], [199.68, 124.8], 220.0, ctb3),
            ),
            (
                "sonic-mini-8k-s",
                printer(
                    "Phrozen Sonic Mini 8K S",
                    [7536, 3240],
                    [165.792, 71.28],
                    170.0,
                    (Format::Prz, None),
                ),
            ),
            // Creality, Peopoly, EPAX on ChiTu boards, `.ctb` v3: "Creality LD-002H.ini", "Creality
            // LD-002R.ini", "Peopoly Phenom L.ini", "EPAX X10.ini", "EPAX E10 Mono.ini", "EPAX X10 4K
            // Mono.ini" (all FILEFORMAT_CTB, FILEVERSION_3; mariner docs/supported-printers.rst lists
            // the LD-002H/R, Phenom L and EPAX E10/X10 as working ChiTu hosts).
            ("ld-002h", printer("Creality LD-002H", [1620, 2560], [82.62, 130.56], 160.0, ctb3)),
            ("ld-002r", printer("Creality LD-002R", [1440, 2560], [68.04, 120.96], 160.0, ctb3)),
            ("phenom-l", printer("Peopoly Phenom L", [3840, 2160], [345.6, 194.4], 400.0, ctb3)),
            ("epax-x10", printer("EPAX X10", [1600, 2560], [135.36, 216.57], 250.0, ctb3)),
            ("epax-e10-mono", printer("EPAX E10 Mono", [3840, 2400], [192.0, 120.0], 250.0, ctb3)),
            ("epax-x10-4k-mono", printer("EPAX X10 4K Mono", [3840, 2400], [192.0, 120.0], 250.0, ctb3)),
            // Anycubic: "Anycubic Photon.ini" (FILEFORMAT_PHOTON, v2), "… Photon Mono.ini" (PWMO),
            // "… Photon Mono SE.ini" (PWMS), "… Photon Mono X.ini" (PWMX), "… Photon Mono 4K.ini"
            // (PWMA), "… Photon Mono X 6K.ini" and "… Photon M3 Plus.ini" (PWMB), "… Photon Mono
            // 2.ini" (PM3N), "… Photon M3.ini" (PM3), "… Photon Mono 4.ini" (PM4N), "… Photon Mono
            // M5.ini" (PM5), "… Photon Mono M5s.ini" (PM5S). The Photon Workshop versions those notes
            // give (516–518) are the writer's to choose: this project writes one layout per extension.
            (
                "photon",
                printer("Anycubic Photon", [1440, 2560], [68.04, 120.96], 155.0, (Format::Photon, None)),
            ),
            (
                "photon-mono",
                printer("Anycubic Photon Mono", [1620, 2560], [82.62, 130.56], 165.0, (Format::Pwmo, None)),
            ),
            (
                "photon-mono-se",
                printer(
                    "Anycubic Photon Mono SE",
                    [1620, 2560],
                    [82.62, 130.56],
                    160.0,
                    (Format::Pwms, None),
                ),
            ),
            (
                "photon-mono-x",
                printer("Anycubic Photon Mono X", [3840, 2400], [192.0, 120.0], 245.0, (Format::Pwmx, None)),
            ),
            (
                "photon-mono-4k",
                printer("Anycubic Photon Mono 4K", [3840, 2400], [134.4, 84.0], 165.0, (Format::Pwma, None)),
            ),
            (
                "photon-mono-x-6k",
                printer(
                    "Anycubic Photon Mono X 6K",
                    [5760, 3600],
                    [198.15, 123.84],
                    245.0,
                    (Format::Pwmb, None),
                ),
            ),
            (
                "photon-mono-m3-plus",
                printer(
                    "Anycubic Photon M3 Plus",
                    [5760, 3600],
                    [198.15, 123.84],
                    245.0,
                    (Format::Pwmb, None),
                ),
            ),
            (
                "photon-mono-2",
                printer("Anycubic Photon Mono 2", [4096, 2560], [143.36, 89.6], 165.0, (Format::Pm3n, None)),
            ),
            (
                "photon-mono-m3",
                printer("Anycubic Photon M3", [4096, 2560], [163.84, 102.4], 180.0, (Format::Pm3, None)),
            ),
            (
                "photon-mono-4",
                printer(
                    "Anycubic Photon Mono 4",
                    [9024, 5120],
                    [153.408, 87.04],
                    165.0,
                    (Format::Pm4n, None),
                ),
            ),
            (
                "photon-mono-m5",
                printer(
                    "Anycubic Photon Mono M5",
                    [11520, 5120],
                    [218.88, 122.88],
                    200.0,
                    (Format::Pm5, None),
                ),
            ),
            (
                "photon-mono-m5s",
                printer(
                    "Anycubic Photon Mono M5s",
                    [11520, 5120],
                    [218.88, 122.88],
                    200.0,
                    (Format::Pm5s, None),
                ),
            ),
            // Prusa: "UVtools Prusa SL1.ini" and "UVtools Prusa SL1S SPEED.ini" (`.sl1` / `.sl1s`).
            // Prusa's SLA firmware (sla-fw, slafw/hardware/sl1/exposure_screen.py, read in the fork
            // achingbrain/sla-fw) gives the same panels: 1440 × 2560 for the SL1; for the SL1S a
            // 540 × 2560 framebuffer on a monochromatic panel (three panel pixels per framebuffer
            // pixel, so 1620 × 2560) of 50 µm pixels. Machine.cs's "SL1S SPEED" has the sides of the
            // .ini's 81 × 128 mm swapped; the .ini's square 50 µm pixels are taken.
            ("sl1", printer("Prusa SL1", [1440, 2560], [68.04, 120.96], 150.0, (Format::Sl1, None))),
            ("sl1s", printer("Prusa SL1S Speed", [1620, 2560], [81.0, 128.0], 150.0, (Format::Sl1s, None))),
            // A 4K class machine: 3840 × 2400 at a 50 µm pitch (the panel of UVtools' "Elegoo
            // Saturn", also mirrored in x, as nearly every ChiTu-board printer in that table is).
            ("generic-4k", printer("Generic 4K MSLA", [3840, 2400], [192.0, 120.0], 200.0, goo)),
        ];
        let printers: BTreeMap<String, PrinterProfile> =
            table.into_iter().map(|(k, p)| (k.into(), p)).collect();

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

    /// The printer profile with key `name`; a refused printer's key is an error saying why.
    pub fn printer(&self, name: &str) -> Result<&PrinterProfile, ProfileError> {
        if let Some(r) = refused_printer(name) {
            return Err(r.error());
        }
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
    // A refused printer stays refused: no override turns it into a profile, none starts from it.
    for (key, patch) in &parsed.profiles {
        if let Some(r) = refused_printer(key).or_else(|| patch.base.as_deref().and_then(refused_printer)) {
            return Err(r.error());
        }
    }
    merge(
        &mut all.printers,
        parsed.profiles,
        "profiles",
        |p, t| {
            p.apply(t);
            // A version belongs to its format: naming another format drops the inherited one.
            if p.format.is_some() && p.format_version.is_none() {
                t.format_version = None;
            }
        },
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
        p.validate(k).map_err(|e| at_value(text, k, e))?;
    }
    for (k, m) in &all.materials {
        m.validate(k)?;
    }
    Ok(all)
}

/// Where `[profiles.<key>]` sets the field an [`ProfileError::Invalid`] names: that error with the
/// line and column of the value, or `e` unchanged when the text does not set it (a built-in's value).
fn at_value(text: &str, key: &str, e: ProfileError) -> ProfileError {
    #[derive(Deserialize)]
    struct Entry {
        format_version: Option<toml::Spanned<toml::Value>>,
        resolution_px: Option<toml::Spanned<toml::Value>>,
        display_mm: Option<toml::Spanned<toml::Value>>,
        z_max_mm: Option<toml::Spanned<toml::Value>>,
    }
    #[derive(Deserialize)]
    struct Spans {
        #[serde(default)]
        profiles: BTreeMap<String, Entry>,
    }
    let ProfileError::Invalid { table, key: k, field, reason } = e else { return e };
    let entry =
        toml::from_str::<Spans>(text).ok().and_then(|s| s.profiles.into_iter().find(|(n, _)| *n == key));
    let span = entry.and_then(|(_, v)| match field {
        "format_version" => v.format_version,
        "resolution_px" => v.resolution_px,
        "display_mm" => v.display_mm,
        "z_max_mm" => v.z_max_mm,
        _ => None,
    });
    match span {
        Some(s) => {
            let (line, column) = line_column(text, s.span().start);
            ProfileError::InvalidAt { line, column, table, key: k, field, reason }
        }
        None => ProfileError::Invalid { table, key: k, field, reason },
    }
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

    /// Each built-in's pixel pitch in µm (x, y) as stated apart from its (pixels, mm) pair, and the
    /// format UVtools' profile for it names (FILEFORMAT_* / FILEVERSION_*; printer-formats.md §1
    /// where there is no profile). Pitches: the makers' published XY resolutions (from memory: their
    /// pages are not among the stored sources), Jupiter's from Elegoo's open hardware repository,
    /// the SL1's and SL1S's from Prusa's SLA firmware (`pixel_size_nm` 46875 and 50000).
    const SOURCES: &[(&str, [f64; 2], &str)] = &[
        ("mars", [47.25, 47.25], ".ctb v3"),
        ("mars-c", [47.25, 47.25], ".ctb v3"),
        ("mars2", [51.0, 51.0], ".ctb v4"),
        ("mars2-pro", [51.0, 51.0], ".ctb v4"),
        ("saturn", [50.0, 50.0], ".ctb v3"),
        ("mars4", [18.0, 18.0], ".goo"),
        ("mars4-max", [34.0, 34.0], ".goo"),
        ("mars4-dlp", [51.875, 51.875], ".goo"),
        ("mars4-ultra", [18.0, 18.0], ".goo"),
        ("mars5", [35.0, 35.0], ".goo"),
        ("saturn3", [19.0, 24.0], ".goo"),
        ("saturn3-ultra", [19.0, 24.0], ".goo"),
        ("saturn4", [19.0, 24.0], ".goo"),
        ("jupiter-se", [51.0, 51.0], ".goo"),
        ("sonic-mini-4k", [35.0, 35.0], ".ctb v3"),
        ("sonic-mighty-4k", [52.0, 52.0], ".ctb v3"),
        ("sonic-mini-8k-s", [22.0, 22.0], ".prz"),
        ("ld-002h", [51.0, 51.0], ".ctb v3"),
        ("ld-002r", [47.25, 47.25], ".ctb v3"),
        ("phenom-l", [90.0, 90.0], ".ctb v3"),
        ("epax-x10", [84.6, 84.6], ".ctb v3"),
        ("epax-e10-mono", [50.0, 50.0], ".ctb v3"),
        ("epax-x10-4k-mono", [50.0, 50.0], ".ctb v3"),
        ("photon", [47.25, 47.25], ".photon"),
        ("photon-mono", [51.0, 51.0], ".pwmo v1"),
        ("photon-mono-se", [51.0, 51.0], ".pwms v1"),
        ("photon-mono-x", [50.0, 50.0], ".pwmx v1"),
        ("photon-mono-4k", [35.0, 35.0], ".pwma v516"),
        ("photon-mono-x-6k", [34.4, 34.4], ".pwmb v516"),
        ("photon-mono-m3-plus", [34.4, 34.4], ".pwmb v516"),
        ("photon-mono-2", [35.0, 35.0], ".pm3n"),
        ("photon-mono-m3", [40.0, 40.0], ".pm3 v516"),
        ("photon-mono-4", [17.0, 17.0], ".pm4n"),
        ("photon-mono-m5", [19.0, 24.0], ".pm5"),
        ("photon-mono-m5s", [19.0, 24.0], ".pm5s"),
        ("sl1", [46.875, 46.875], ".sl1"),
        ("sl1s", [50.0, 50.0], ".sl1s"),
        ("generic-4k", [50.0, 50.0], ".goo"),
    ];

    #[test]
    fn every_builtin_multiplies_out_to_its_sources_pitch_in_the_format_its_profile_names() {
        let p = Profiles::builtin();
        let listed: Vec<&str> = SOURCES.iter().map(|s| s.0).collect();
        let built: Vec<&str> = p.printers.keys().map(String::as_str).collect();
        let mut sorted = listed.clone();
        sorted.sort_unstable();
        assert_eq!(sorted, built, "every built-in has its source figures here, and no more");
        assert!(built.len() >= 30, "{} built-ins", built.len());
        for &(key, pitch_um, format) in SOURCES {
            let q = p.printer(key).unwrap();
            q.validate(key).unwrap();
            for k in 0..2 {
                let got_um = q.display_mm[k] / q.resolution_px[k] as f64 * 1e3;
                assert!(
                    (got_um - pitch_um[k]).abs() <= 1.0,
                    "{key} axis {k}: {got_um} µm, source {pitch_um:?}"
                );
            }
            assert_eq!(q.file_format().to_string(), format, "{key}");
            assert!(q.format.versions().contains(&q.file_format().version), "{key}");
            assert!(q.z_max_mm > 0.0 && q.mirror_x && !q.mirror_y, "{key}");
        }
    }

    #[test]
    fn encrypted_ctb_printers_are_refused_by_name_and_cannot_come_back_by_config() {
        let p = Profiles::builtin();
        for want in [
            "mars3",
            "mars3-pro",
            "saturn-s",
            "saturn2",
            "saturn-8k",
            "jupiter",
            "sonic-mini-8k",
            "sonic-mighty-8k",
            "sonic-mega-8k",
            "sonic-mighty-revo",
            "saturn4-ultra",
            "mars5-ultra",
        ] {
            assert!(refused_printer(want).is_some(), "{want} is not in the refused list");
        }
        for r in REFUSED_PRINTERS {
            assert!(!p.printers.contains_key(r.key), "{} is both refused and a profile", r.key);
            let e = p.printer(r.key).unwrap_err();
            let text = e.to_string();
            assert!(matches!(&e, ProfileError::Refused { key, .. } if key == r.key), "{text}");
            assert!(text.contains(r.name) && text.contains("encrypted .ctb"), "{text}");
            assert!(text.contains("printer-formats.md §2") && text.contains("`direct`"), "{text}");
            if let (Some([w, h]), Some([dx, dy])) = (r.resolution_px, r.display_mm) {
                assert!(w > 0 && h > 0 && dx > 0.0 && dy > 0.0, "{}", r.key);
            }
        }
        let e = p.printer("saturn2").unwrap_err().to_string();
        assert!(e.contains("Elegoo Saturn 2") && e.contains("reverse engineering"), "{e}");
        let e = p.printer("saturn4-ultra").unwrap_err().to_string();
        assert!(e.contains("UVtools' profiles say encrypted .ctb; .goo acceptance unconfirmed"), "{e}");
        assert!(e.contains("sdcp"), "{e}");
        // Neither an override of its key nor an entry based on it makes a sliceable profile.
        for text in ["[profiles.saturn2]\nformat = \"goo\"\n", "[profiles.mine]\nbase = \"mars3\"\n"] {
            let e = load_profiles(Some(text)).unwrap_err();
            assert!(matches!(e, ProfileError::Refused { .. }), "{text}: {e}");
        }
    }

    #[test]
    fn a_config_format_overrides_the_builtin_and_a_bad_one_names_line_and_column() {
        let text = "[profiles.mars4]\nformat = \"ctb\"\n\n[profiles.mars2-pro]\nformat = \"goo\"\n\n\
                    [profiles.saturn4]\nformat = \"ctb\"\nformat_version = 4\n\n\
                    [profiles.mine]\nbase = \"mars2\"\nname = \"Mine\"\n";
        let p = load_profiles(Some(text)).unwrap();
        let f = |k: &str| p.printer(k).unwrap().file_format().to_string();
        assert_eq!(f("mars4"), ".ctb v3", "a format named alone takes its default version");
        assert_eq!(f("mars2-pro"), ".goo", "another format drops the built-in's .ctb version");
        assert_eq!(f("saturn4"), ".ctb v4");
        assert_eq!(f("mine"), ".ctb v4", "a new entry inherits its base's format and version");
        assert_eq!(f("saturn3"), ".goo", "untouched built-ins keep theirs");

        let e = load_profiles(Some("[profiles.mars4]\nformat = \"ctbx\"\n")).unwrap_err();
        match &e {
            ProfileError::Toml { line, column, message } => {
                assert_eq!((*line, *column), (2, 10), "{e}");
                assert!(message.contains("ctbx") || message.contains("variant"), "{e}");
            }
            other => panic!("wrong error {other}"),
        }
        let e = load_profiles(Some("[profiles.mars4]\nformat = \"goo\"\nformat_version = 4\n")).unwrap_err();
        match &e {
            ProfileError::InvalidAt { line, column, field, .. } => {
                assert_eq!((*line, *column, *field), (3, 18, "format_version"), "{e}");
                assert!(e.to_string().contains("line 3, column 18") && e.to_string().contains(".goo"), "{e}");
            }
            other => panic!("wrong error {other}"),
        }
        let e = load_profiles(Some("[profiles.saturn]\nformat_version = 5\n")).unwrap_err().to_string();
        assert!(
            e.contains("line 2, column 18") && e.contains("[profiles.saturn]") && e.contains("[3, 4]"),
            "{e}"
        );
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
