//! `config.ini` (what the printer reads) and `prusaslicer.ini` (the slicer's settings): `key = value`
//! lines, keys sorted, as PrusaSlicer writes them.
//!
//! How the job's fields map (facts: PrusaSlicer `SL1.cpp` `fill_iniconf`, slafw `configs/project.py`
//! and `project/project.py`, UVtools `SL1File.cs`):
//! - `expTime` / `expTimeFirst`: normal and bottom exposure, s (PrusaSlicer `exposure_time`,
//!   `initial_exposure_time`).
//! - `numFade` (PrusaSlicer `faded_layers`): slafw exposes layer 0 for `expTimeFirst`, steps layers
//!   1 ..= numFade − 2 evenly down, and exposes layer numFade − 1 on for `expTime` ("Prusa Slicer
//!   counterintuitively includes both the Initial exposure time layer and standard Exposure times
//!   layer into the Faded layers"; minimum 2, maximum 200). So the printer always has exactly one
//!   bottom layer, and `numFade = transition_layers + 2`; the step, (first − normal)/(numFade − 1),
//!   is this project's transition (`(j + 1)/(transition + 1)` of the way). Older firmware held
//!   three first layers; PrusaSlicer 2.6 and later and current slafw agree on one.
//! - `numFast` + `numSlow`: the layer count (slow: more than `area_fill`, 35 %, of the display lit;
//!   the firmware recounts them when it analyses the project).
//! - `layerHeight`, `layerHeightFirst` (slafw's first-layer height, 0.05 mm unless given), mm.
//! - `printTime` s, `usedMaterial` ml (volume / 1000), `materialName`, `printerProfile` (the printer
//!   name), `printerModel` (`SL1`, `SL1S`: the firmware refuses another model's project),
//!   `printerVariant` (`default`), `jobDir` (the layer names' prefix).
//! - `prusaslicer.ini`: `display_pixels_x/y` = `resolution_px`, `display_width/height` =
//!   `display_mm`, `display_orientation`, `display_mirror_x/y` (see [`Orientation`]),
//!   `max_print_height` = `z_max_mm`; weight and price as `material_density` (g/ml) and
//!   `bottle_cost` per `bottle_volume` ml, which is how UVtools reads them back.
//! - What the Prusa printers do not use (they tilt the vat instead of lifting) travels in
//!   `printer_notes` as UVtools' keywords (`LightOffDelay_0.5`, `BottomLiftHeight_8`, …, one per
//!   line, lines separated by a literal `\n`), plus `AntiAliasing_<level>`.

use super::{Orientation, CONFIG_INI, PRUSASLICER_INI};
use crate::job::PrintLayer;
use crate::slice::format::{FileFormat, Format, JobHeader, PrintSettings};
use std::collections::BTreeMap;

/// Most layers `numFade` can span (slafw's maximum).
pub const MAX_FADE: u32 = 200;
/// Percent of the display lit above which a layer needs the slow tilt (PrusaSlicer's `area_fill`).
pub const AREA_FILL_PERCENT: f64 = 35.0;

/// What is wrong in one of the two ini files.
#[derive(Debug, thiserror::Error)]
#[error("{entry}: {what}")]
pub struct ConfigError {
    /// `config.ini` or `prusaslicer.ini`.
    pub entry: &'static str,
    /// The key and what is wrong with it.
    pub what: String,
}

/// An ini file as `key = value` pairs, kept sorted by key (PrusaSlicer's order).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Ini(pub BTreeMap<String, String>);

impl Ini {
    /// Parse `text`; blank lines and `#` / `;` comments are skipped, anything else needs an `=`.
    pub fn parse(text: &str, entry: &'static str) -> Result<Ini, ConfigError> {
        let mut map = BTreeMap::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') || line.starts_with(';') {
                continue;
            }
            let Some((k, v)) = line.split_once('=') else {
                return Err(ConfigError { entry, what: format!("line {} has no `=`: {line:?}", n + 1) });
            };
            map.insert(k.trim().to_string(), v.trim().to_string());
        }
        Ok(Ini(map))
    }

    /// The file's text: `key = value\n` per key, in key order.
    pub fn text(&self) -> String {
        self.0.iter().map(|(k, v)| format!("{k} = {v}\n")).collect()
    }

    fn set(&mut self, key: &str, value: impl ToString) {
        self.0.insert(key.to_string(), value.to_string());
    }
}

/// Reads typed values out of one ini file, naming the file and key in every error.
struct Keys<'a> {
    ini: &'a Ini,
    entry: &'static str,
}

impl Keys<'_> {
    fn err(&self, what: String) -> ConfigError {
        ConfigError { entry: self.entry, what }
    }

    fn text(&self, key: &str) -> Result<&str, ConfigError> {
        self.ini.0.get(key).map(String::as_str).ok_or_else(|| self.err(format!("no `{key}`")))
    }

    fn opt_text(&self, key: &str) -> &str {
        self.ini.0.get(key).map_or("", String::as_str)
    }

    fn num(&self, key: &str) -> Result<f64, ConfigError> {
        let v = self.text(key)?;
        match v.parse::<f64>() {
            Ok(x) if x.is_finite() => Ok(x),
            _ => Err(self.err(format!("`{key} = {v}` is not a number"))),
        }
    }

    fn opt_num(&self, key: &str, default: f64) -> Result<f64, ConfigError> {
        if self.ini.0.contains_key(key) {
            self.num(key)
        } else {
            Ok(default)
        }
    }

    fn count(&self, key: &str) -> Result<u32, ConfigError> {
        let v = self.text(key)?;
        v.parse::<u32>().map_err(|_| self.err(format!("`{key} = {v}` is not a count")))
    }

    fn flag(&self, key: &str) -> Result<bool, ConfigError> {
        match self.text(key)? {
            "1" => Ok(true),
            "0" => Ok(false),
            v => Err(self.err(format!("`{key} = {v}` is neither 0 nor 1"))),
        }
    }
}

/// The settings the Prusa printers do not use, kept in `printer_notes` under UVtools' keywords.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[allow(missing_docs)] // Each is the PrintSettings field of the same name.
pub struct Motion {
    pub light_off_s: f32,
    pub bottom_light_off_s: f32,
    pub lift_mm: f32,
    pub bottom_lift_mm: f32,
    pub lift_speed_mm_min: f32,
    pub bottom_lift_speed_mm_min: f32,
    pub retract_speed_mm_min: f32,
    pub bottom_retract_speed_mm_min: f32,
    pub pwm: u8,
    pub bottom_pwm: u8,
}

/// The keyword of each [`Motion`] field (UVtools `SL1File.cs` `Keyword_*`).
const MOTION_KEYWORDS: [&str; 10] = [
    "LightOffDelay",
    "BottomLightOffDelay",
    "LiftHeight",
    "BottomLiftHeight",
    "LiftSpeed",
    "BottomLiftSpeed",
    "RetractSpeed",
    "BottomRetractSpeed",
    "LightPWM",
    "BottomLightPWM",
];
/// The keyword of the anti-aliasing level.
const AA_KEYWORD: &str = "AntiAliasing";

impl Motion {
    fn values(&self) -> [f32; 10] {
        [
            self.light_off_s,
            self.bottom_light_off_s,
            self.lift_mm,
            self.bottom_lift_mm,
            self.lift_speed_mm_min,
            self.bottom_lift_speed_mm_min,
            self.retract_speed_mm_min,
            self.bottom_retract_speed_mm_min,
            self.pwm as f32,
            self.bottom_pwm as f32,
        ]
    }
}

/// Everything this project writes to and reads from the two ini files, typed.
///
/// Numbers are kept as `f64` parsed from their text so that per-layer values computed from them
/// (exposures, heights) match the slicer's, which computes in `f64` from the same decimal values.
#[derive(Clone, Debug, PartialEq)]
pub struct Sl1Config {
    /// Prefix of the layer PNGs' names.
    pub job_dir: String,
    /// `expTime`, s.
    pub exposure_s: f64,
    /// `expTimeFirst`, s.
    pub first_exposure_s: f64,
    /// `layerHeight`, mm.
    pub layer_height_mm: f64,
    /// `layerHeightFirst`, mm.
    pub first_layer_height_mm: f64,
    /// `numFade`: first, stepped and first normal layer.
    pub num_fade: u32,
    /// `numFast`.
    pub num_fast: u32,
    /// `numSlow`.
    pub num_slow: u32,
    /// `printTime`, s.
    pub print_time_s: f64,
    /// `usedMaterial`, ml.
    pub used_material_ml: f64,
    /// `printerModel`.
    pub printer_model: String,
    /// `printerProfile` (the printer's name).
    pub printer_profile: String,
    /// `materialName`.
    pub material_name: String,
    /// `display_pixels_x`, `display_pixels_y`.
    pub resolution_px: [u32; 2],
    /// `display_width`, `display_height`, mm.
    pub display_mm: [f64; 2],
    /// `display_orientation`.
    pub orientation: Orientation,
    /// `display_mirror_x`, `display_mirror_y`, as the file says them.
    pub display_mirror: [bool; 2],
    /// `max_print_height`, mm.
    pub max_print_height_mm: f64,
    /// `material_density`, g/ml.
    pub density_g_ml: f64,
    /// `bottle_cost`.
    pub bottle_cost: f64,
    /// `bottle_volume`, ml.
    pub bottle_volume_ml: f64,
    /// `gamma_correction` (0: PrusaSlicer thresholded, no anti-aliasing).
    pub gamma_correction: f64,
    /// The `printer_notes` keywords, when present.
    pub motion: Option<Motion>,
    /// The `AntiAliasing_` keyword, when present.
    pub aa: Option<u8>,
}

/// `x` as the shortest decimal that reads back as the same `f32`.
fn num32(x: f32) -> String {
    format!("{x}")
}

impl Sl1Config {
    /// The files' content for `h`, its layers named `<job_dir>00000.png` …; `slow_layers` of them
    /// are more than [`AREA_FILL_PERCENT`] lit. Errors name what the printer cannot do.
    pub fn from_job(h: &JobHeader, job_dir: &str, slow_layers: u32) -> Result<Sl1Config, String> {
        let s = &h.settings;
        if s.bottom_layers != 1 {
            return Err(format!(
                "the material has {} bottom layers; the Prusa firmware exposes exactly one for expTimeFirst \
                 (then numFade − 2 stepped layers): use a material with bottom_layers = 1",
                s.bottom_layers
            ));
        }
        if s.transition_layers + 2 > MAX_FADE {
            return Err(format!(
                "{} transition layers: numFade would be {}, the firmware takes at most {MAX_FADE}",
                s.transition_layers,
                s.transition_layers + 2
            ));
        }
        let orientation = Orientation::for_job(h.format.format, h.resolution_px);
        let display_mirror = match orientation {
            Orientation::Landscape => [h.mirror_x, h.mirror_y],
            Orientation::Portrait => [!h.mirror_y, !h.mirror_x],
        };
        let ml = h.volume_mm3 as f64 / 1000.0;
        // Weight and price as UVtools reads them: ml × density, ml × cost / volume.
        let (density, cost) =
            if ml > 0.0 { (h.weight_g as f64 / ml, h.price as f64 / ml * 1000.0) } else { (0.0, 0.0) };
        let model = super::printer_model(h.format.format, h.resolution_px);
        let num = |x: f32| num32(x).parse::<f64>().unwrap_or(x as f64);
        Ok(Sl1Config {
            job_dir: job_dir.to_string(),
            exposure_s: num(s.exposure_s),
            first_exposure_s: num(s.bottom_exposure_s),
            layer_height_mm: num(h.layer_height_mm),
            first_layer_height_mm: num(h.layer_height_mm),
            num_fade: s.transition_layers + 2,
            num_fast: h.layers - slow_layers.min(h.layers),
            num_slow: slow_layers.min(h.layers),
            print_time_s: num(h.print_time_s),
            used_material_ml: ml,
            printer_model: model.to_string(),
            printer_profile: h.printer_name.clone(),
            material_name: h.material_name.clone(),
            resolution_px: h.resolution_px,
            display_mm: [num(h.display_mm[0]), num(h.display_mm[1])],
            orientation,
            display_mirror,
            max_print_height_mm: num(h.z_max_mm),
            density_g_ml: density,
            bottle_cost: cost,
            bottle_volume_ml: 1000.0,
            gamma_correction: if h.aa > 1 { 1.0 } else { 0.0 },
            motion: Some(Motion {
                light_off_s: s.light_off_s,
                bottom_light_off_s: s.bottom_light_off_s,
                lift_mm: s.lift_mm,
                bottom_lift_mm: s.bottom_lift_mm,
                lift_speed_mm_min: s.lift_speed_mm_min,
                bottom_lift_speed_mm_min: s.bottom_lift_speed_mm_min,
                retract_speed_mm_min: s.retract_speed_mm_min,
                bottom_retract_speed_mm_min: s.bottom_retract_speed_mm_min,
                pwm: s.pwm,
                bottom_pwm: s.bottom_pwm,
            }),
            aa: Some(h.aa),
        })
    }

    /// Layers in the file: `numFast + numSlow`.
    pub fn layers(&self) -> u32 {
        self.num_fast.saturating_add(self.num_slow)
    }

    /// The name of layer `index`'s PNG.
    pub fn layer_name(&self, index: u32) -> String {
        format!("{}{index:05}.png", self.job_dir)
    }

    /// `config.ini`, stamped `created` (`YYYY-MM-DD at HH:MM:SS UTC`).
    pub fn config_ini(&self, created: &str) -> String {
        let mut ini = Ini::default();
        ini.set("action", "print");
        ini.set("expTime", self.exposure_s);
        ini.set("expTimeFirst", self.first_exposure_s);
        ini.set("expUserProfile", 0);
        ini.set("fileCreationTimestamp", created);
        ini.set("hollow", 0);
        ini.set("jobDir", &self.job_dir);
        ini.set("layerHeight", self.layer_height_mm);
        ini.set("layerHeightFirst", self.first_layer_height_mm);
        ini.set("materialName", &self.material_name);
        ini.set("numFade", self.num_fade);
        ini.set("numFast", self.num_fast);
        ini.set("numSlow", self.num_slow);
        ini.set("printProfile", "");
        ini.set("printTime", self.print_time_s);
        ini.set("printerModel", &self.printer_model);
        ini.set("printerProfile", &self.printer_profile);
        ini.set("printerVariant", if self.printer_model.is_empty() { "" } else { "default" });
        ini.set("prusaSlicerVersion", concat!("lampshade-", env!("CARGO_PKG_VERSION")));
        ini.set("usedMaterial", self.used_material_ml);
        ini.text()
    }

    /// `prusaslicer.ini`: the display, the material's numbers and the notes keywords.
    pub fn prusaslicer_ini(&self) -> String {
        let mut ini = Ini::default();
        let flag = |b: bool| if b { 1 } else { 0 };
        ini.set("bottle_cost", self.bottle_cost);
        ini.set("bottle_volume", self.bottle_volume_ml);
        ini.set("display_height", self.display_mm[1]);
        ini.set("display_mirror_x", flag(self.display_mirror[0]));
        ini.set("display_mirror_y", flag(self.display_mirror[1]));
        ini.set(
            "display_orientation",
            match self.orientation {
                Orientation::Landscape => "landscape",
                Orientation::Portrait => "portrait",
            },
        );
        ini.set("display_pixels_x", self.resolution_px[0]);
        ini.set("display_pixels_y", self.resolution_px[1]);
        ini.set("display_width", self.display_mm[0]);
        ini.set("exposure_time", self.exposure_s);
        ini.set("faded_layers", self.num_fade);
        ini.set("gamma_correction", self.gamma_correction);
        ini.set("initial_exposure_time", self.first_exposure_s);
        ini.set("initial_layer_height", self.first_layer_height_mm);
        ini.set("layer_height", self.layer_height_mm);
        ini.set("material_density", self.density_g_ml);
        ini.set("max_print_height", self.max_print_height_mm);
        ini.set("printer_model", &self.printer_model);
        ini.set("printer_settings_id", &self.printer_profile);
        ini.set("printer_technology", "SLA");
        ini.set("printer_variant", if self.printer_model.is_empty() { "" } else { "default" });
        ini.set("sla_archive_format", "SL1");
        ini.set("sla_material_settings_id", &self.material_name);
        ini.set("thumbnails", "400x400,800x480");
        let mut notes: Vec<String> = Vec::new();
        if let Some(m) = &self.motion {
            notes.extend(MOTION_KEYWORDS.iter().zip(m.values()).map(|(k, v)| format!("{k}_{}", num32(v))));
        }
        if let Some(aa) = self.aa {
            notes.push(format!("{AA_KEYWORD}_{aa}"));
        }
        if !self.printer_model.is_empty() {
            // The keywords PrusaSlicer's own profile carries, so its profiles match on import.
            notes.push("PRINTER_VENDOR_PRUSA3D".into());
            notes.push(format!("PRINTER_MODEL_{}", self.printer_model));
        }
        ini.set("printer_notes", notes.join("\\n"));
        ini.text()
    }

    /// Parse the two files, checking every value this project uses.
    pub fn read(config_ini: &str, prusaslicer_ini: &str) -> Result<Sl1Config, ConfigError> {
        let cfg = Ini::parse(config_ini, CONFIG_INI)?;
        let ps = Ini::parse(prusaslicer_ini, PRUSASLICER_INI)?;
        let c = Keys { ini: &cfg, entry: CONFIG_INI };
        let p = Keys { ini: &ps, entry: PRUSASLICER_INI };
        let num_fade = c.count("numFade")?;
        if !(2..=MAX_FADE).contains(&num_fade) {
            return Err(c.err(format!(
                "`numFade = {num_fade}`: the firmware takes 2 ..= {MAX_FADE} (the first and the first normal layer \
                 count)"
            )));
        }
        let job_dir = c.text("jobDir")?.to_string();
        if job_dir.is_empty() {
            return Err(c.err("`jobDir` is empty: the layers have no names".into()));
        }
        let layer_height_mm = c.num("layerHeight")?;
        if layer_height_mm <= 0.0 {
            return Err(c.err(format!("`layerHeight = {layer_height_mm}` is not a layer height")));
        }
        let orientation = match p.text("display_orientation")? {
            "landscape" => Orientation::Landscape,
            "portrait" => Orientation::Portrait,
            v => return Err(p.err(format!("`display_orientation = {v}` is neither landscape nor portrait"))),
        };
        let resolution_px = [p.count("display_pixels_x")?, p.count("display_pixels_y")?];
        if resolution_px.contains(&0) {
            return Err(p.err(format!("the display is {} × {} pixels", resolution_px[0], resolution_px[1])));
        }
        let (motion, aa) = read_notes(p.opt_text("printer_notes"), &p)?;
        Ok(Sl1Config {
            job_dir,
            exposure_s: c.num("expTime")?,
            first_exposure_s: c.num("expTimeFirst")?,
            layer_height_mm,
            first_layer_height_mm: c.opt_num("layerHeightFirst", 0.05)?,
            num_fade,
            num_fast: c.count("numFast")?,
            num_slow: c.count("numSlow")?,
            print_time_s: c.opt_num("printTime", 0.0)?,
            used_material_ml: c.opt_num("usedMaterial", 0.0)?,
            printer_model: c.opt_text("printerModel").to_string(),
            printer_profile: c.opt_text("printerProfile").to_string(),
            material_name: c.opt_text("materialName").to_string(),
            resolution_px,
            display_mm: [p.num("display_width")?, p.num("display_height")?],
            orientation,
            display_mirror: [p.flag("display_mirror_x")?, p.flag("display_mirror_y")?],
            max_print_height_mm: p.num("max_print_height")?,
            density_g_ml: p.opt_num("material_density", 0.0)?,
            bottle_cost: p.opt_num("bottle_cost", 0.0)?,
            bottle_volume_ml: p.opt_num("bottle_volume", 0.0)?,
            gamma_correction: p.opt_num("gamma_correction", 1.0)?,
            motion,
            aa,
        })
    }

    /// The header these files describe, for a file in `format`.
    pub fn to_job(&self, format: Format) -> JobHeader {
        let m = self.motion.unwrap_or(Motion { pwm: 255, bottom_pwm: 255, ..Motion::default() });
        let [mx, my] = self.display_mirror;
        let (mirror_x, mirror_y) = match self.orientation {
            Orientation::Landscape => (mx, my),
            Orientation::Portrait => (!my, !mx),
        };
        JobHeader {
            format: FileFormat::new(format),
            printer_name: self.printer_profile.clone(),
            material_name: self.material_name.clone(),
            resolution_px: self.resolution_px,
            display_mm: [self.display_mm[0] as f32, self.display_mm[1] as f32],
            z_max_mm: self.max_print_height_mm as f32,
            mirror_x,
            mirror_y,
            layer_height_mm: self.layer_height_mm as f32,
            layers: self.layers(),
            // PrusaSlicer's raster is anti-aliased to the full 8 bits unless gamma is 0; 16 is the
            // finest level this project slices with.
            aa: self.aa.unwrap_or(if self.gamma_correction > 0.0 { 16 } else { 1 }),
            settings: PrintSettings {
                bottom_layers: 1,
                transition_layers: self.num_fade - 2,
                exposure_s: self.exposure_s as f32,
                bottom_exposure_s: self.first_exposure_s as f32,
                light_off_s: m.light_off_s,
                bottom_light_off_s: m.bottom_light_off_s,
                lift_mm: m.lift_mm,
                bottom_lift_mm: m.bottom_lift_mm,
                lift_speed_mm_min: m.lift_speed_mm_min,
                bottom_lift_speed_mm_min: m.bottom_lift_speed_mm_min,
                retract_speed_mm_min: m.retract_speed_mm_min,
                bottom_retract_speed_mm_min: m.bottom_retract_speed_mm_min,
                pwm: m.pwm,
                bottom_pwm: m.bottom_pwm,
            },
            print_time_s: self.print_time_s as f32,
            volume_mm3: (self.used_material_ml * 1000.0) as f32,
            weight_g: (self.used_material_ml * self.density_g_ml) as f32,
            price: if self.bottle_volume_ml > 0.0 {
                (self.used_material_ml * self.bottle_cost / self.bottle_volume_ml) as f32
            } else {
                0.0
            },
        }
    }

    /// Exposure of layer `index`, s: the firmware's fade (it truncates to whole milliseconds),
    /// computed as the slicer computes its transition so both give the same value.
    pub fn exposure_for_layer(&self, index: u32) -> f64 {
        let steps = (self.num_fade - 1) as f64;
        match index {
            0 => self.first_exposure_s,
            i if i + 1 < self.num_fade => {
                self.first_exposure_s + (self.exposure_s - self.first_exposure_s) * (i as f64 / steps)
            }
            _ => self.exposure_s,
        }
    }

    /// Layer `index`'s settings (no mask): bottom values for layer 0, the others' after it.
    pub fn layer(&self, index: u32) -> PrintLayer {
        let m = self.motion.unwrap_or(Motion { pwm: 255, bottom_pwm: 255, ..Motion::default() });
        let bottom = index == 0;
        let pick = |b: f32, n: f32| if bottom { b } else { n };
        // The slicer's z is (index + 1) × height; the firmware's first layer may differ.
        let z = if self.first_layer_height_mm == self.layer_height_mm {
            (index + 1) as f64 * self.layer_height_mm
        } else {
            self.first_layer_height_mm + index as f64 * self.layer_height_mm
        };
        PrintLayer {
            index,
            z_mm: z as f32,
            exposure_s: self.exposure_for_layer(index) as f32,
            light_off_delay_s: pick(m.bottom_light_off_s, m.light_off_s),
            lift_mm: pick(m.bottom_lift_mm, m.lift_mm),
            lift_speed_mm_min: pick(m.bottom_lift_speed_mm_min, m.lift_speed_mm_min),
            retract_speed_mm_min: pick(m.bottom_retract_speed_mm_min, m.retract_speed_mm_min),
            pwm: if bottom { m.bottom_pwm } else { m.pwm },
            mask: Vec::new(),
        }
    }
}

/// The keywords of `printer_notes`: all ten motion ones or none, and the anti-aliasing level.
fn read_notes(notes: &str, p: &Keys<'_>) -> Result<(Option<Motion>, Option<u8>), ConfigError> {
    // PrusaSlicer escapes the notes' line breaks as a literal `\n`.
    let lines: Vec<&str> = notes.split("\\n").flat_map(|l| l.split('\n')).map(str::trim).collect();
    let find = |key: &str| -> Result<Option<f64>, ConfigError> {
        let prefix = format!("{key}_");
        let Some(v) = lines.iter().find_map(|l| l.strip_prefix(prefix.as_str())) else { return Ok(None) };
        match v.parse::<f64>() {
            Ok(x) if x.is_finite() && x >= 0.0 => Ok(Some(x)),
            _ => Err(p.err(format!("printer_notes: `{key}_{v}` is not a number"))),
        }
    };
    let mut values = [0f64; 10];
    let mut found = 0;
    for (k, slot) in MOTION_KEYWORDS.iter().zip(values.iter_mut()) {
        if let Some(v) = find(k)? {
            *slot = v;
            found += 1;
        }
    }
    let pwm = |v: f64, key: &str| -> Result<u8, ConfigError> {
        if v <= 255.0 && v.fract() == 0.0 {
            Ok(v as u8)
        } else {
            Err(p.err(format!("printer_notes: `{key}_{v}` is not a PWM value 0 ..= 255")))
        }
    };
    let motion = match found {
        0 => None,
        10 => Some(Motion {
            light_off_s: values[0] as f32,
            bottom_light_off_s: values[1] as f32,
            lift_mm: values[2] as f32,
            bottom_lift_mm: values[3] as f32,
            lift_speed_mm_min: values[4] as f32,
            bottom_lift_speed_mm_min: values[5] as f32,
            retract_speed_mm_min: values[6] as f32,
            bottom_retract_speed_mm_min: values[7] as f32,
            pwm: pwm(values[8], MOTION_KEYWORDS[8])?,
            bottom_pwm: pwm(values[9], MOTION_KEYWORDS[9])?,
        }),
        n => {
            // UVtools reads each alone with its own default; this project keeps all or none, so
            // a partial set would mix someone's values with made-up ones.
            let missing: Vec<&str> =
                MOTION_KEYWORDS.iter().copied().filter(|k| find(k).ok().flatten().is_none()).collect();
            return Err(p.err(format!(
                "printer_notes has {n} of the 10 motion keywords; missing {}",
                missing.join(", ")
            )));
        }
    };
    let aa = match find(AA_KEYWORD)? {
        None => None,
        Some(v) if (1.0..=255.0).contains(&v) && v.fract() == 0.0 => Some(v as u8),
        Some(v) => return Err(p.err(format!("printer_notes: `{AA_KEYWORD}_{v}` is not a level 1 ..= 255"))),
    };
    Ok((motion, aa))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header() -> JobHeader {
        JobHeader {
            format: FileFormat::new(Format::Sl1s),
            printer_name: "Original Prusa SL1S SPEED".into(),
            material_name: "translucent-white".into(),
            resolution_px: [2560, 1620],
            display_mm: [128.0, 81.0],
            z_max_mm: 150.0,
            mirror_x: true,
            mirror_y: false,
            layer_height_mm: 0.05,
            layers: 120,
            aa: 16,
            settings: PrintSettings {
                bottom_layers: 1,
                transition_layers: 6,
                exposure_s: 3.2,
                bottom_exposure_s: 35.0,
                light_off_s: 0.5,
                bottom_light_off_s: 1.0,
                lift_mm: 5.0,
                bottom_lift_mm: 8.0,
                lift_speed_mm_min: 180.0,
                bottom_lift_speed_mm_min: 60.0,
                retract_speed_mm_min: 210.0,
                bottom_retract_speed_mm_min: 120.0,
                pwm: 200,
                bottom_pwm: 255,
            },
            print_time_s: 1234.5,
            volume_mm3: 4321.123,
            weight_g: 4.7532,
            price: 0.1296,
        }
    }

    #[test]
    fn the_header_survives_both_files() {
        let h = header();
        let c = Sl1Config::from_job(&h, "shade", 7).unwrap();
        let created = "2026-01-02 at 03:04:05 UTC";
        let (ci, pi) = (c.config_ini(created), c.prusaslicer_ini());
        assert!(ci.contains("numFade = 8\n") && ci.contains("printerModel = SL1S\n"), "{ci}");
        assert!(ci.contains("numFast = 113\n") && ci.contains("numSlow = 7\n"), "{ci}");
        // The SL1S at PrusaSlicer's 2560 × 1620 is portrait, with PrusaSlicer's mirrors.
        assert!(pi.contains("display_orientation = portrait\n"), "{pi}");
        assert!(pi.contains("display_mirror_x = 1\n") && pi.contains("display_mirror_y = 0\n"), "{pi}");
        let keys: Vec<&str> = ci.lines().map(|l| l.split(" = ").next().unwrap()).collect();
        assert!(keys.windows(2).all(|w| w[0] < w[1]), "keys sorted as PrusaSlicer writes them: {keys:?}");
        let back = Sl1Config::read(&ci, &pi).unwrap();
        assert_eq!(back, c);
        assert_eq!(back.to_job(Format::Sl1s), h);
    }

    #[test]
    fn exposures_follow_the_firmware_fade() {
        // slafw's example: numFade 5, first 10 s, normal 1 s → 10, 7.75, 5.5, 3.25, then 1.
        let mut h = header();
        h.settings.transition_layers = 3;
        h.settings.bottom_exposure_s = 10.0;
        h.settings.exposure_s = 1.0;
        let c = Sl1Config::from_job(&h, "j", 0).unwrap();
        let e: Vec<f64> = (0..6).map(|i| c.exposure_for_layer(i)).collect();
        assert_eq!(e, [10.0, 7.75, 5.5, 3.25, 1.0, 1.0]);
        assert_eq!(c.layer(0).lift_mm, 8.0);
        assert_eq!(c.layer(1).lift_mm, 5.0);
        assert_eq!(c.layer(1).pwm, 200);
        assert!((c.layer(9).z_mm - 0.5).abs() < 1e-6);
    }

    #[test]
    fn what_the_printer_cannot_do_is_refused() {
        let mut h = header();
        h.settings.bottom_layers = 5;
        let e = Sl1Config::from_job(&h, "j", 0).unwrap_err();
        assert!(e.contains("5 bottom layers"), "{e}");
        h.settings.bottom_layers = 1;
        h.settings.transition_layers = 199;
        assert!(Sl1Config::from_job(&h, "j", 0).unwrap_err().contains("at most 200"));
    }

    #[test]
    fn bad_values_name_the_file_and_key() {
        let c = Sl1Config::from_job(&header(), "j", 0).unwrap();
        let (ci, pi) = (c.config_ini("now"), c.prusaslicer_ini());
        let e = Sl1Config::read(&ci.replace("expTime = 3.2", "expTime = fast"), &pi).unwrap_err();
        assert_eq!(e.to_string(), "config.ini: `expTime = fast` is not a number");
        let e = Sl1Config::read(&ci.replace("numFade = 8", "numFade = 1"), &pi).unwrap_err();
        assert!(e.to_string().starts_with("config.ini: `numFade = 1`"), "{e}");
        let e = Sl1Config::read(&ci, &pi.replace("display_pixels_x = 2560\n", "")).unwrap_err();
        assert_eq!(e.to_string(), "prusaslicer.ini: no `display_pixels_x`");
        let e = Sl1Config::read(&ci, &pi.replace("LiftSpeed_180", "LiftSpeed_x")).unwrap_err();
        assert!(e.to_string().contains("printer_notes: `LiftSpeed_x`"), "{e}");
        let e = Sl1Config::read(&ci, &pi.replace("RetractSpeed_210\\n", "")).unwrap_err();
        assert!(e.to_string().contains("missing RetractSpeed"), "{e}");
        let e = Sl1Config::read("jobDir\n", &pi).unwrap_err();
        assert!(e.to_string().starts_with("config.ini: line 1 has no `=`"), "{e}");
    }

    #[test]
    fn a_generic_panel_claims_no_prusa_model() {
        let mut h = header();
        h.format = FileFormat::new(Format::Sl1);
        h.resolution_px = [3840, 2400];
        let c = Sl1Config::from_job(&h, "j", 0).unwrap();
        assert_eq!((c.printer_model.as_str(), c.orientation), ("", Orientation::Landscape));
        assert_eq!(c.display_mirror, [true, false]);
        h.resolution_px = [1440, 2560];
        let c = Sl1Config::from_job(&h, "j", 0).unwrap();
        assert_eq!((c.printer_model.as_str(), c.orientation), ("SL1", Orientation::Landscape));
        h.resolution_px = [2560, 1440];
        let c = Sl1Config::from_job(&h, "j", 0).unwrap();
        assert_eq!((c.printer_model.as_str(), c.orientation), ("SL1", Orientation::Portrait));
    }
}
