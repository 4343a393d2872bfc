//! Printer job files: one interface, one module per format family.
//!
//! Architecture invariant: a format module turns the slicer's layers into its vendor's bytes and
//! back, nothing else. Layers cross this boundary as [`PrintLayer`]s whose mask is `.goo` run-length
//! image data (the slicer's native encoding, decoded run by run, never as a bitmap), and headers as
//! [`JobHeader`]. The printer link reads every format through [`open`], never a module directly.
//!
//! Families: [`goo`] (Elegoo `.goo`, Phrozen `.prz`), [`chitu`] (Chitubox `.ctb`, `.cbddlp`, `.photon`), [`pws`]
//! (Anycubic Photon Workshop `.pwmo` … `.pm5s`), [`sl1`] (Prusa `.sl1` / `.sl1s`, a zip of PNGs).

pub mod chitu;
pub mod goo;
pub mod png;
pub mod pws;
pub mod sl1;
pub(crate) mod sync;

use crate::job::{LayerSource, PrintLayer};
use image::RgbImage;
use std::ops::Range;
use std::path::{Path, PathBuf};

/// A printer file format, named by its file extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
#[allow(missing_docs)] // Each variant is its extension.
pub enum Format {
    Goo,
    Prz,
    Ctb,
    Cbddlp,
    Photon,
    Pwmo,
    Pwms,
    Pwmx,
    Pwma,
    Pwmb,
    Pm3,
    Pm3n,
    Pm4n,
    Pm5,
    Pm5s,
    Sl1,
    Sl1s,
}

/// Formats that share one layout (and one module).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Family {
    /// Elegoo `.goo` (and Phrozen `.prz`, the same layout under another name).
    Goo,
    /// Chitubox `.ctb`, `.cbddlp`, `.photon` (ChiTu boards).
    Chitu,
    /// Anycubic Photon Workshop `.pw*` / `.pm*`.
    PhotonWorkshop,
    /// Prusa `.sl1`, `.sl1s`: a zip of layer PNGs and an ini.
    Zip,
}

impl Format {
    /// Every format, in the profile key order.
    pub const ALL: [Format; 17] = [
        Format::Goo,
        Format::Prz,
        Format::Ctb,
        Format::Cbddlp,
        Format::Photon,
        Format::Pwmo,
        Format::Pwms,
        Format::Pwmx,
        Format::Pwma,
        Format::Pwmb,
        Format::Pm3,
        Format::Pm3n,
        Format::Pm4n,
        Format::Pm5,
        Format::Pm5s,
        Format::Sl1,
        Format::Sl1s,
    ];

    /// The file extension (and profile key), lower case without the dot.
    pub fn extension(self) -> &'static str {
        match self {
            Format::Goo => "goo",
            Format::Prz => "prz",
            Format::Ctb => "ctb",
            Format::Cbddlp => "cbddlp",
            Format::Photon => "photon",
            Format::Pwmo => "pwmo",
            Format::Pwms => "pwms",
            Format::Pwmx => "pwmx",
            Format::Pwma => "pwma",
            Format::Pwmb => "pwmb",
            Format::Pm3 => "pm3",
            Format::Pm3n => "pm3n",
            Format::Pm4n => "pm4n",
            Format::Pm5 => "pm5",
            Format::Pm5s => "pm5s",
            Format::Sl1 => "sl1",
            Format::Sl1s => "sl1s",
        }
    }

    /// The format a file name's extension names (case-insensitive).
    pub fn from_path(path: &Path) -> Option<Format> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        Format::ALL.into_iter().find(|f| f.extension() == ext)
    }

    /// The family whose module reads and writes this format.
    pub fn family(self) -> Family {
        match self {
            Format::Goo | Format::Prz => Family::Goo,
            Format::Ctb | Format::Cbddlp | Format::Photon => Family::Chitu,
            Format::Sl1 | Format::Sl1s => Family::Zip,
            _ => Family::PhotonWorkshop,
        }
    }

    /// The layout versions this project writes, the default first (one entry: no choice).
    pub fn versions(self) -> &'static [u32] {
        match self {
            Format::Ctb => &[3, 4],
            Format::Cbddlp | Format::Photon => &[2],
            Format::Goo | Format::Prz => &[3],
            // Photon Workshop: the versions UVtools' AnycubicFile.cs allows per extension, the
            // default first — 1 (what PrusaSlicer 2.9 writes) where allowed, else the version of
            // the model's profile (UVtools' PrusaSlicer/printer/*.ini FILEVERSION_*); pm4n has no
            // list there and is taken as its generation's (pm3n, pm5) 517.
            Format::Pwmo | Format::Pwms | Format::Pwmx => &[1, 515, 516],
            Format::Pwma | Format::Pm3 => &[516, 515],
            Format::Pwmb => &[516, 515, 517],
            Format::Pm3n | Format::Pm4n | Format::Pm5 => &[517],
            Format::Pm5s => &[518],
            _ => &[1],
        }
    }

    /// Grey levels one pixel of a layer can hold (2: lit or not).
    ///
    /// `.goo` and the zip formats store 8 bits, `.ctb` 7, the Photon Workshop RLE 16 levels;
    /// `.cbddlp` / `.photon` one bit plane per anti-aliasing level, so `aa` levels plus off.
    pub fn grey_levels(self, aa: u8) -> u16 {
        match self.family() {
            Family::Goo | Family::Zip => 256,
            Family::PhotonWorkshop => 16,
            Family::Chitu if self == Format::Ctb => 128,
            Family::Chitu => aa.max(1) as u16 + 1,
        }
    }

    /// The value a pixel of grey `g` (0..=255, the rasterizer's coverage) reads back as from this
    /// format's file, on the same 0..=255 scale: what the printer will expose.
    pub fn stored_grey(self, aa: u8, g: u8) -> u8 {
        let levels = self.grey_levels(aa) as u32;
        if levels >= 256 {
            return g;
        }
        // Nearest of `levels` evenly spaced values 0, 255/(n-1), …, 255; full stays full.
        let n = levels - 1;
        let k = (g as u32 * n + 127) / 255;
        ((k * 255 + n / 2) / n) as u8
    }

    /// Sizes (width, height) of the preview images the file carries, in file order.
    pub fn preview_sizes(self) -> &'static [(u32, u32)] {
        match self.family() {
            Family::Goo => &[(116, 116), (290, 290)],
            Family::Chitu => &[(400, 300), (200, 125)],
            Family::PhotonWorkshop => &[(224, 168)],
            Family::Zip => &[(400, 400), (800, 480)],
        }
    }
}

impl std::fmt::Display for Format {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, ".{}", self.extension())
    }
}

/// A format and the layout version to write (`.ctb` 3 or 4).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub struct FileFormat {
    /// The format.
    pub format: Format,
    /// The layout version (one of `format.versions()`).
    pub version: u32,
}

impl FileFormat {
    /// `format` at its default version.
    pub fn new(format: Format) -> FileFormat {
        FileFormat { format, version: format.versions()[0] }
    }
}

impl std::fmt::Display for FileFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.format.versions().len() > 1 {
            write!(f, "{} v{}", self.format, self.version)
        } else {
            write!(f, "{}", self.format)
        }
    }
}

/// The material's print parameters as a file's header carries them (each layer's own are in its
/// [`PrintLayer`]).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct PrintSettings {
    /// Bottom (burn-in) layers.
    pub bottom_layers: u32,
    /// Layers stepping from the bottom exposure to the normal one.
    pub transition_layers: u32,
    /// Normal exposure, s.
    pub exposure_s: f32,
    /// Bottom exposure, s.
    pub bottom_exposure_s: f32,
    /// Light-off delay, s.
    pub light_off_s: f32,
    /// Bottom light-off delay, s.
    pub bottom_light_off_s: f32,
    /// Lift distance, mm.
    pub lift_mm: f32,
    /// Bottom lift distance, mm.
    pub bottom_lift_mm: f32,
    /// Lift speed, mm/min.
    pub lift_speed_mm_min: f32,
    /// Bottom lift speed, mm/min.
    pub bottom_lift_speed_mm_min: f32,
    /// Retract speed, mm/min.
    pub retract_speed_mm_min: f32,
    /// Bottom retract speed, mm/min.
    pub bottom_retract_speed_mm_min: f32,
    /// Light PWM, 0..=255.
    pub pwm: u8,
    /// Bottom light PWM, 0..=255.
    pub bottom_pwm: u8,
}

/// What a job file says about the whole print: the printer, the material's settings and the totals.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct JobHeader {
    /// Format and version of the file.
    pub format: FileFormat,
    /// Machine name the file names.
    pub printer_name: String,
    /// Material (profile) name.
    pub material_name: String,
    /// Display resolution (x, y), pixels.
    pub resolution_px: [u32; 2],
    /// Display size (x, y), mm.
    pub display_mm: [f32; 2],
    /// Build height, mm.
    pub z_max_mm: f32,
    /// Layer images mirrored left to right.
    pub mirror_x: bool,
    /// Layer images mirrored top to bottom.
    pub mirror_y: bool,
    /// Layer height, mm.
    pub layer_height_mm: f32,
    /// Layers in the file (at [`create`]: the layers that will be written).
    pub layers: u32,
    /// Anti-aliasing level the slicer used (1: none).
    pub aa: u8,
    /// The material's settings.
    pub settings: PrintSettings,
    /// Estimated print time, s.
    pub print_time_s: f32,
    /// Resin volume, mm³ (file formats store ml: mm³ / 1000).
    pub volume_mm3: f32,
    /// Resin weight, g.
    pub weight_g: f32,
    /// Resin cost.
    pub price: f32,
}

/// What is wrong with a job file, or why it cannot be made.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    /// Reading or writing failed.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        error: std::io::Error,
    },
    /// The content breaks the format.
    #[error("{path}: {what}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong and where.
        what: String,
    },
    /// The file is in a format (or a variant of one) this project cannot read or write.
    #[error("{path}: {what}")]
    Unsupported {
        /// The file.
        path: PathBuf,
        /// Which format or variant, and why.
        what: String,
    },
}

impl FormatError {
    /// An I/O error on `path`.
    pub fn io(path: &Path) -> impl Fn(std::io::Error) -> FormatError + '_ {
        move |error| FormatError::Io { path: path.to_path_buf(), error }
    }

    /// A format error on `path`.
    pub fn format(path: &Path, what: impl Into<String>) -> FormatError {
        FormatError::Format { path: path.to_path_buf(), what: what.into() }
    }
}

/// Writes one job file layer by layer, streaming: layers go to disk as they come (memory is bounded
/// by one layer), and the file appears under its name only at [`JobWriter::finish`].
pub trait JobWriter: Send {
    /// Append the next layer (layers come in order, 0 first; the mask is `.goo` image data).
    fn write_layer(&mut self, layer: &PrintLayer) -> Result<(), FormatError>;
    /// An encoder of this file's layer data that works apart from the writer, so that the slicer
    /// encodes the layers in flight in parallel; `None` where the mask is written as it is (`.goo`).
    fn encoder(&self) -> Option<Box<dyn LayerEncoder>> {
        None
    }
    /// Append the next layer, its data already made by this writer's [`JobWriter::encoder`].
    fn write_encoded(&mut self, layer: &PrintLayer, encoded: EncodedLayer) -> Result<(), FormatError> {
        let _ = encoded;
        self.write_layer(layer)
    }
    /// Write the final header (totals known) and previews (at `format.preview_sizes()`, in that
    /// order; other sizes are scaled), sync, and rename into place.
    fn finish(self: Box<Self>, header: &JobHeader, previews: &[RgbImage]) -> Result<(), FormatError>;
}

/// Encodes layer masks into one file's layer data; shared by the slicer's threads.
pub trait LayerEncoder: Send + Sync {
    /// Layer `index`'s data from its mask (`.goo` image data).
    fn encode(&self, index: u32, mask: &[u8]) -> Result<EncodedLayer, FormatError>;
}

/// A layer's data in a format's own encoding, as its module's encoder made it (opaque elsewhere).
pub struct EncodedLayer {
    data: Box<dyn std::any::Any + Send>,
    bytes: usize,
}

impl EncodedLayer {
    /// Wrap a module's own encoded layer, which holds about `bytes` bytes.
    pub(crate) fn new<T: Send + 'static>(data: T, bytes: usize) -> EncodedLayer {
        EncodedLayer { data: Box::new(data), bytes }
    }

    /// About how many bytes the encoded layer holds (what bounds the layers kept in flight).
    pub fn bytes(&self) -> usize {
        self.bytes
    }

    /// The module's own value back, or `None` if another module's encoder made it.
    pub(crate) fn into_inner<T: 'static>(self) -> Option<T> {
        self.data.downcast::<T>().ok().map(|b| *b)
    }
}

impl std::fmt::Debug for EncodedLayer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("EncodedLayer")
    }
}

/// A job file opened for reading: header parsed, layers indexed, layers decoded on demand (each
/// given back as `.goo` image data, checked to cover exactly width × height pixels).
pub trait JobReader: LayerSource {
    /// The file's header.
    fn header(&self) -> &JobHeader;
    /// The preview images, in file order.
    fn previews(&mut self) -> Result<Vec<RgbImage>, FormatError>;
    /// Byte range of each layer in the file, in order: what a printer reading the file from its
    /// start has read when it reaches that layer (the ChiTu `M4000` counter's table).
    fn layer_spans(&self) -> Vec<Range<u64>>;
    /// Layer `index`'s settings without its mask (cheap where the format indexes them).
    fn layer_settings(&mut self, index: u32) -> Result<PrintLayer, FormatError>;
}

/// Create a writer for `header.format` at `path` (the file appears at `finish`).
pub fn create(path: &Path, header: &JobHeader) -> Result<Box<dyn JobWriter>, FormatError> {
    if !header.format.format.versions().contains(&header.format.version) {
        return Err(FormatError::Unsupported {
            path: path.into(),
            what: format!(
                "{} has no version {} (this project writes {:?})",
                header.format.format,
                header.format.version,
                header.format.format.versions()
            ),
        });
    }
    match header.format.format.family() {
        Family::Goo => goo::job::create(path, header),
        Family::Chitu => chitu::create(path, header),
        Family::PhotonWorkshop => pws::create(path, header),
        Family::Zip => sl1::create(path, header),
    }
}

/// Open the job file at `path`, recognised by its first bytes (the extension decides only between
/// formats that share a layout).
pub fn open(path: &Path) -> Result<Box<dyn JobReader>, FormatError> {
    use std::io::Read;
    let mut head = [0u8; 16];
    let mut f = std::fs::File::open(path).map_err(FormatError::io(path))?;
    let mut n = 0;
    while n < head.len() {
        match f.read(&mut head[n..]).map_err(FormatError::io(path))? {
            0 => break,
            k => n += k,
        }
    }
    drop(f);
    let head = &head[..n];
    let by_name = Format::from_path(path);
    let family = if goo::job::sniff(head) {
        Family::Goo
    } else if chitu::sniff(head) {
        Family::Chitu
    } else if pws::sniff(head) {
        Family::PhotonWorkshop
    } else if sl1::sniff(head) {
        Family::Zip
    } else {
        let named = by_name.map(|f| format!(" (its name says {f})")).unwrap_or_default();
        return Err(FormatError::format(
            path,
            format!("not a printer job file{named}: its first bytes {head:02x?} match no format this project reads"),
        ));
    };
    let format = by_name.filter(|f| f.family() == family);
    match family {
        Family::Goo => goo::job::open(path, format.unwrap_or(Format::Goo)),
        Family::Chitu => chitu::open(path, format),
        Family::PhotonWorkshop => pws::open(path, format),
        Family::Zip => sl1::open(path, format),
    }
}

/// The runs (grey, length) of a layer's `.goo` image data, in row-major pixel order.
pub fn mask_runs(mask: &[u8]) -> Result<Vec<(u8, u32)>, goo::RleError> {
    let mut runs = Vec::new();
    goo::decode_runs(mask, |g, n| runs.push((g, n)))?;
    Ok(runs)
}

/// `.goo` image data from runs (grey, length) in row-major pixel order; adjacent equal runs merge.
pub fn mask_from_runs(runs: impl IntoIterator<Item = (u8, u32)>) -> Vec<u8> {
    let mut e = goo::RleEncoder::new();
    for (g, n) in runs {
        e.run(g, n);
    }
    e.finish()
}

/// `img` scaled to `w` × `h` (a preview rendered at another size).
pub fn fit_preview(img: &RgbImage, w: u32, h: u32) -> RgbImage {
    if img.dimensions() == (w, h) {
        img.clone()
    } else {
        image::imageops::resize(img, w, h, image::imageops::FilterType::Triangle)
    }
}

/// The path a writer writes to before renaming into place: `name.part` beside `path`.
pub fn part_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(".part");
    path.with_file_name(name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stored_grey_keeps_off_and_full_and_rounds_to_the_formats_levels() {
        for f in Format::ALL {
            for aa in [1u8, 4, 8, 16] {
                assert_eq!(f.stored_grey(aa, 0), 0, "{f} aa {aa}");
                assert_eq!(f.stored_grey(aa, 255), 255, "{f} aa {aa}");
                let levels: std::collections::BTreeSet<u8> =
                    (0..=255).map(|g| f.stored_grey(aa, g)).collect();
                assert_eq!(levels.len() as u16, f.grey_levels(aa), "{f} aa {aa}");
            }
        }
        assert_eq!(Format::Pwmx.stored_grey(16, 17), 17);
        assert_eq!(Format::Pwmx.stored_grey(16, 8), 0);
        assert_eq!(Format::Pwmx.stored_grey(16, 9), 17);
        assert_eq!(Format::Cbddlp.stored_grey(1, 127), 0);
        assert_eq!(Format::Cbddlp.stored_grey(1, 128), 255);
    }

    #[test]
    fn extensions_name_their_format_and_family() {
        for f in Format::ALL {
            assert_eq!(
                Format::from_path(Path::new(&format!("a/JOB.{}", f.extension().to_uppercase()))),
                Some(f)
            );
        }
        assert_eq!(Format::Pm5s.family(), Family::PhotonWorkshop);
        assert_eq!(Format::Photon.family(), Family::Chitu);
        assert_eq!(Format::from_path(Path::new("x.stl")), None);
    }
}
