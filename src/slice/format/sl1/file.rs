//! The archive: written layer by layer into a `.part` zip and renamed whole at `finish`; read with
//! every layer's entry indexed and checked against `config.ini` before the first layer is decoded.

use super::config::{Sl1Config, AREA_FILL_PERCENT};
use super::layer::{read_png, write_png};
use super::preview::{decode_thumbnail, encode_thumbnail, is_thumbnail, thumbnail_name};
use super::{Orientation, CONFIG_INI, PRUSASLICER_INI};
use crate::job::{LayerError, LayerSource, PrintLayer};
use crate::slice::format::sync::{BackgroundSync, SYNC_EVERY};
use crate::slice::format::{
    fit_preview, part_path, EncodedLayer, Format, FormatError, JobHeader, JobReader, JobWriter, LayerEncoder,
};
use image::RgbImage;
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::ops::Range;
use std::path::{Path, PathBuf};
use zip::write::SimpleFileOptions;
use zip::{CompressionMethod, ZipArchive, ZipWriter};

/// A zip error on `path` as the formats' error: I/O stays I/O, the rest says what was being done.
fn zip_error(path: &Path, doing: &str, e: zip::result::ZipError) -> FormatError {
    match e {
        zip::result::ZipError::Io(error) => FormatError::Io { path: path.to_path_buf(), error },
        e => FormatError::format(path, format!("{doing}: {e}")),
    }
}

/// Now in UTC as the zip's entry time and as `config.ini`'s `YYYY-MM-DD at HH:MM:SS UTC`.
fn now() -> (zip::DateTime, String) {
    let t = crate::slice::format::goo::file_time_now();
    let n = |r: Range<usize>| t.get(r).and_then(|s| s.parse::<u16>().ok()).unwrap_or(0);
    let dt = zip::DateTime::from_date_and_time(
        n(0..4),
        n(5..7) as u8,
        n(8..10) as u8,
        n(11..13) as u8,
        n(14..16) as u8,
        n(17..19) as u8,
    )
    .unwrap_or_default();
    (dt, format!("{} at {} UTC", &t[..10], &t[11..]))
}

/// Writes a `.sl1` / `.sl1s` layer by layer: each layer's PNG goes into the archive as it comes,
/// the ini files and thumbnails at `finish`.
pub struct Sl1Writer {
    zip: Option<ZipWriter<BufWriter<File>>>,
    part: PathBuf,
    path: PathBuf,
    format: Format,
    resolution: [u32; 2],
    orientation: Orientation,
    job_dir: String,
    time: zip::DateTime,
    created: String,
    layers: u32,
    slow_layers: u32,
    written: u64,
    synced_at: u64,
    sync: Option<BackgroundSync>,
}

impl Sl1Writer {
    /// Start `path` (written as `path.part` until `finish`) for `header`'s format and display.
    pub fn create(path: &Path, header: &JobHeader) -> Result<Self, FormatError> {
        let format = header.format.format;
        if !matches!(format, Format::Sl1 | Format::Sl1s) {
            return Err(FormatError::Unsupported {
                path: path.into(),
                what: format!("{format} is not a zip job"),
            });
        }
        // The layers are named after the file, as PrusaSlicer names them after its project.
        let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let job_dir = if stem.is_empty() { "job".to_string() } else { stem };
        // Refuse what the printer cannot do before any layer is made.
        Sl1Config::from_job(header, &job_dir, 0).map_err(|what| FormatError::Unsupported {
            path: path.into(),
            what: format!("{format}: {what}"),
        })?;
        let part = part_path(path);
        let file = File::create(&part).map_err(FormatError::io(&part))?;
        let sync = BackgroundSync::start(&file);
        let (time, created) = now();
        Ok(Sl1Writer {
            zip: Some(ZipWriter::new(BufWriter::with_capacity(1 << 20, file))),
            part,
            path: path.to_path_buf(),
            format,
            resolution: header.resolution_px,
            orientation: Orientation::for_job(format, header.resolution_px),
            job_dir,
            time,
            created,
            layers: 0,
            slow_layers: 0,
            written: 0,
            synced_at: 0,
            sync,
        })
    }

    fn options(&self, method: CompressionMethod) -> SimpleFileOptions {
        SimpleFileOptions::default().compression_method(method).last_modified_time(self.time)
    }

    /// Add a whole entry (the ini files, thumbnails).
    fn entry(&mut self, name: &str, bytes: &[u8]) -> Result<(), FormatError> {
        let options = self.options(CompressionMethod::Deflated);
        let zip = self.zip.as_mut().expect("writer not finished");
        zip.start_file(name, options).map_err(|e| zip_error(&self.part, name, e))?;
        zip.write_all(bytes).map_err(FormatError::io(&self.part))
    }

    /// The names the layers get: `<jobDir>00000.png` ….
    pub fn job_dir(&self) -> &str {
        &self.job_dir
    }
}

/// Encodes masks into one file's layer PNGs.
#[derive(Clone, Debug)]
struct Sl1Encoder {
    path: PathBuf,
    resolution: [u32; 2],
    orientation: Orientation,
}

/// One layer as [`Sl1Encoder`] made it: the PNG and its Σ grey.
struct Sl1Layer {
    png: Vec<u8>,
    grey_sum: u64,
}

impl LayerEncoder for Sl1Encoder {
    fn encode(&self, index: u32, mask: &[u8]) -> Result<EncodedLayer, FormatError> {
        let mut png = Vec::new();
        let written = write_png(&mut png, self.resolution, self.orientation, mask)
            .map_err(|e| FormatError::format(&self.path, format!("layer {index}: {e}")))?;
        let bytes = png.len();
        Ok(EncodedLayer::new(Sl1Layer { png, grey_sum: written.grey_sum }, bytes))
    }
}

impl Sl1Writer {
    fn layer_encoder(&self) -> Sl1Encoder {
        Sl1Encoder { path: self.path.clone(), resolution: self.resolution, orientation: self.orientation }
    }

    /// Add the next layer's PNG to the archive, and sync now and then.
    fn append_layer(&mut self, layer: Sl1Layer) -> Result<(), FormatError> {
        let index = self.layers;
        let name = format!("{}{index:05}.png", self.job_dir);
        // Stored: the PNG is deflated already, near deflate's limit where the layer is dark, and a
        // second deflate cost more than the whole PNG coding (a 12K job: 2.2 s CPU for 2× smaller).
        let options = self.options(CompressionMethod::Stored);
        let zip = self.zip.as_mut().expect("writer not finished");
        zip.start_file(name.as_str(), options).map_err(|e| zip_error(&self.part, &name, e))?;
        zip.write_all(&layer.png).map_err(FormatError::io(&self.part))?;
        let pixels = self.resolution[0] as f64 * self.resolution[1] as f64;
        if layer.grey_sum as f64 / 255.0 > pixels * AREA_FILL_PERCENT / 100.0 {
            self.slow_layers += 1;
        }
        self.layers += 1;
        self.written += layer.png.len() as u64;
        if self.written - self.synced_at >= SYNC_EVERY {
            if let Some(s) = &self.sync {
                // What is still buffered goes with the next request.
                zip.flush().map_err(FormatError::io(&self.part))?;
                s.request();
            }
            self.synced_at = self.written;
        }
        Ok(())
    }
}

impl JobWriter for Sl1Writer {
    fn write_layer(&mut self, layer: &PrintLayer) -> Result<(), FormatError> {
        let encoded = self.layer_encoder().encode(self.layers, &layer.mask)?;
        self.write_encoded(layer, encoded)
    }

    fn encoder(&self) -> Option<Box<dyn LayerEncoder>> {
        Some(Box::new(self.layer_encoder()))
    }

    fn write_encoded(&mut self, _layer: &PrintLayer, encoded: EncodedLayer) -> Result<(), FormatError> {
        let Some(l) = encoded.into_inner::<Sl1Layer>() else {
            return Err(FormatError::format(&self.path, "a layer encoded for another format".to_string()));
        };
        self.append_layer(l)
    }

    fn finish(mut self: Box<Self>, header: &JobHeader, previews: &[RgbImage]) -> Result<(), FormatError> {
        if header.format.format != self.format || header.resolution_px != self.resolution {
            return Err(FormatError::format(
                &self.path,
                format!(
                    "the layers were written for {} at {:?} pixels, the final header says {} at {:?}",
                    self.format, self.resolution, header.format.format, header.resolution_px
                ),
            ));
        }
        let mut h = header.clone();
        h.layers = self.layers;
        let config = Sl1Config::from_job(&h, &self.job_dir, self.slow_layers)
            .map_err(|what| FormatError::Unsupported { path: self.path.clone(), what })?;
        self.entry(CONFIG_INI, config.config_ini(&self.created).as_bytes())?;
        self.entry(PRUSASLICER_INI, config.prusaslicer_ini().as_bytes())?;
        for (&(w, ht), img) in self.format.preview_sizes().iter().zip(previews) {
            let png = encode_thumbnail(&fit_preview(img, w, ht))
                .map_err(|e| FormatError::format(&self.path, format!("thumbnail {w}x{ht}: {e}")))?;
            self.entry(&thumbnail_name(w, ht), &png)?;
        }
        let part = self.part.clone();
        let zip = self.zip.take().expect("writer not finished");
        let out = zip.finish().map_err(|e| zip_error(&part, "closing the archive", e))?;
        let file =
            out.into_inner().map_err(|e| FormatError::Io { path: part.clone(), error: e.into_error() })?;
        if let Some(mut s) = self.sync.take() {
            s.stop();
        }
        file.sync_all().map_err(FormatError::io(&part))?;
        std::fs::rename(&part, &self.path).map_err(FormatError::io(&part))
    }
}

impl Drop for Sl1Writer {
    fn drop(&mut self) {
        // An unfinished writer leaves no partial file behind; after `finish` the part is gone already.
        if self.zip.is_some() {
            self.zip = None;
            let _ = std::fs::remove_file(&self.part);
        }
    }
}

/// One layer's entry in the archive.
#[derive(Clone, Debug)]
struct LayerEntry {
    index: usize,
    name: String,
    span: Range<u64>,
}

/// A `.sl1` / `.sl1s` opened for reading: the ini files parsed, every layer's entry found, layers
/// decoded on demand.
pub struct Sl1Reader {
    zip: ZipArchive<BufReader<File>>,
    path: PathBuf,
    config: Sl1Config,
    header: JobHeader,
    layers: Vec<LayerEntry>,
    thumbnails: Vec<(usize, String)>,
}

/// The text of entry `name`.
fn entry_text(zip: &mut ZipArchive<BufReader<File>>, path: &Path, name: &str) -> Result<String, FormatError> {
    let mut f = match zip.by_name(name) {
        Ok(f) => f,
        Err(zip::result::ZipError::FileNotFound) => {
            return Err(FormatError::format(path, format!("no {name} in the archive: not a Prusa SL1 job")))
        }
        Err(e) => return Err(zip_error(path, name, e)),
    };
    let mut text = String::new();
    f.read_to_string(&mut text).map_err(|e| FormatError::format(path, format!("{name}: {e}")))?;
    Ok(text)
}

impl Sl1Reader {
    /// Open `path`: `named` is the format its extension names (else `printerModel` decides).
    pub fn open(path: &Path, named: Option<Format>) -> Result<Self, FormatError> {
        let file = File::open(path).map_err(FormatError::io(path))?;
        let mut zip = ZipArchive::new(BufReader::with_capacity(1 << 16, file)).map_err(|e| match e {
            zip::result::ZipError::Io(error) => FormatError::Io { path: path.to_path_buf(), error },
            e => FormatError::format(path, format!("not a whole zip archive: {e}")),
        })?;
        let config_ini = entry_text(&mut zip, path, CONFIG_INI)?;
        let prusaslicer_ini = entry_text(&mut zip, path, PRUSASLICER_INI)?;
        let config = Sl1Config::read(&config_ini, &prusaslicer_ini)
            .map_err(|e| FormatError::format(path, e.to_string()))?;
        let n = config.layers();
        let mut layers = Vec::with_capacity((n as usize).min(zip.len()));
        for i in 0..n {
            let name = config.layer_name(i);
            let Some(index) = zip.index_for_name(&name) else {
                return Err(FormatError::format(
                    path,
                    format!("layer {i}: no entry {name} (config.ini counts {n} layers, numFast + numSlow)"),
                ));
            };
            let f = zip.by_index_raw(index).map_err(|e| zip_error(path, &name, e))?;
            let start = f.header_start();
            let end = f.data_start().unwrap_or(start) + f.compressed_size();
            drop(f);
            layers.push(LayerEntry { index, name, span: start..end });
        }
        // The firmware prints every PNG named after jobDir: one more than config.ini counts would be
        // printed too, so the file is inconsistent.
        let jd = config.job_dir.as_str();
        let counted = |name: &str| {
            let digits = name.strip_prefix(jd).and_then(|s| s.strip_suffix(".png"));
            digits.and_then(|d| d.parse::<u32>().ok()).is_some_and(|i| i < n && config.layer_name(i) == name)
        };
        if let Some(extra) = zip.file_names().find(|name| {
            name.starts_with(jd) && name.ends_with(".png") && !is_thumbnail(name) && !counted(name)
        }) {
            return Err(FormatError::format(
                path,
                format!("entry {extra} is a layer image beyond the {n} layers config.ini counts"),
            ));
        }
        let mut thumbnails: Vec<(usize, String)> = (0..zip.len())
            .filter_map(|i| zip.name_for_index(i).filter(|n| is_thumbnail(n)).map(|n| (i, n.to_string())))
            .collect();
        thumbnails.sort_unstable_by_key(|(i, _)| *i);
        let format = match named {
            Some(f @ (Format::Sl1 | Format::Sl1s)) => f,
            _ if config.printer_model == "SL1S" => Format::Sl1s,
            _ => Format::Sl1,
        };
        let header = config.to_job(format);
        Ok(Sl1Reader { zip, path: path.to_path_buf(), config, header, layers, thumbnails })
    }

    /// The parsed ini files.
    pub fn config(&self) -> &Sl1Config {
        &self.config
    }

    /// Layer `index`'s mask as `.goo` image data, every check done (size, grey, entry checksum).
    pub fn read_mask(&mut self, index: u32) -> Result<Vec<u8>, FormatError> {
        let Some(e) = self.layers.get(index as usize) else {
            return Err(FormatError::format(
                &self.path,
                format!("no layer {index} (the file has {})", self.layers.len()),
            ));
        };
        let what = |e: &dyn std::fmt::Display, name: &str| format!("layer {index} ({name}): {e}");
        let mut f =
            self.zip.by_index(e.index).map_err(|err| zip_error(&self.path, &what(&err, &e.name), err))?;
        let mask = read_png(&mut f, self.header.resolution_px, self.config.orientation)
            .map_err(|err| FormatError::format(&self.path, what(&err, &e.name)))?;
        // Read the entry to its end, where the zip checks its CRC-32.
        std::io::copy(&mut f, &mut std::io::sink())
            .map_err(|err| FormatError::format(&self.path, what(&err, &e.name)))?;
        Ok(mask)
    }
}

impl LayerSource for Sl1Reader {
    fn layer_count(&self) -> u32 {
        self.layers.len() as u32
    }

    fn layer(&mut self, index: u32) -> Result<PrintLayer, LayerError> {
        let mask = self.read_mask(index).map_err(|e| LayerError { index, reason: e.to_string() })?;
        Ok(PrintLayer { mask, ..self.config.layer(index) })
    }
}

impl JobReader for Sl1Reader {
    fn header(&self) -> &JobHeader {
        &self.header
    }

    fn previews(&mut self) -> Result<Vec<RgbImage>, FormatError> {
        let mut out = Vec::with_capacity(self.thumbnails.len());
        for (index, name) in &self.thumbnails {
            let mut f = self.zip.by_index(*index).map_err(|e| zip_error(&self.path, name, e))?;
            let mut bytes = Vec::new();
            f.read_to_end(&mut bytes).map_err(|e| FormatError::format(&self.path, format!("{name}: {e}")))?;
            out.push(
                decode_thumbnail(&bytes)
                    .map_err(|e| FormatError::format(&self.path, format!("{name}: {e}")))?,
            );
        }
        Ok(out)
    }

    fn layer_spans(&self) -> Vec<Range<u64>> {
        self.layers.iter().map(|e| e.span.clone()).collect()
    }

    fn layer_settings(&mut self, index: u32) -> Result<PrintLayer, FormatError> {
        if index as usize >= self.layers.len() {
            return Err(FormatError::format(
                &self.path,
                format!("no layer {index} (the file has {})", self.layers.len()),
            ));
        }
        Ok(self.config.layer(index))
    }
}
