//! The file: written layer by layer to a `.part` file (the sections before the images have fixed
//! sizes once the layer count is known, so they are rewritten in place at `finish`), and read with
//! every section's address and length checked against the file.

use super::header::*;
use super::rle::{decode_runs, grey_level, Pw0Encoder};
use super::{machine, preview, Machine, MACHINES};
use crate::job::{LayerError, LayerSource, PrintLayer};
use crate::slice::format::sync::{BackgroundSync, SYNC_EVERY};
use crate::slice::format::{
    goo, mask_from_runs, part_path, EncodedLayer, FileFormat, Format, FormatError, JobHeader, JobReader,
    JobWriter, LayerEncoder, PrintSettings,
};
use image::RgbImage;
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::ops::Range;
use std::path::{Path, PathBuf};

/// Where each section goes in a file of one version and layer count (0: absent).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
struct Layout {
    mark: FileMark,
}

impl Layout {
    /// The sections in the order UVtools writes them, the images last; `Err` if the table alone
    /// would not fit the format's 32-bit addresses.
    fn new(version: u32, layers: u32) -> Option<Layout> {
        let mut m = FileMark { version, tables: FileMark::tables_for(version), ..FileMark::default() };
        let mut at = FileMark::size(version) as u64;
        let mut place = |size: u64| {
            let a = at;
            at += size;
            a
        };
        m.header = place((SECTION_BASE + Header::payload_len(version)) as u64) as u32;
        m.preview = place(preview::SIZE as u64) as u32;
        if version >= 515 {
            m.color_table = place(COLOR_TABLE as u64) as u32;
        }
        let layer_def = place((SECTION_BASE + 4) as u64 + LAYER_ENTRY as u64 * layers as u64);
        if version >= 516 {
            m.extra = place(EXTRA as u64) as u32;
            m.machine = place(MachineSection::size(version) as u64) as u32;
        }
        if version >= 517 {
            m.software = place(SOFTWARE as u64) as u32;
            m.model = place(MODEL as u64) as u32;
        }
        if version >= 518 {
            m.sub_layer_def = place(sub_images_size(layers) as u64) as u32;
        }
        if at > u32::MAX as u64 {
            return None;
        }
        m.layer_def = layer_def as u32;
        m.layer_image = at as u32;
        if version == 515 {
            // UVtools writes 515 files so, the extra table's address on the images.
            m.extra = m.layer_image;
        }
        Some(Layout { mark: m })
    }
}

/// Speeds: the format stores mm/s, the project mm/min (in f64 so the round trip loses least).
fn mm_s(mm_min: f32) -> f32 {
    (mm_min as f64 / 60.0) as f32
}

fn mm_min(mm_s: f32) -> f32 {
    (mm_s as f64 * 60.0) as f32
}

/// Writes a Photon Workshop file layer by layer.
pub struct PwsWriter {
    out: BufWriter<File>,
    part: PathBuf,
    path: PathBuf,
    created: JobHeader,
    layout: Layout,
    entries: Vec<LayerEntry>,
    /// End of the data written so far.
    written: u64,
    synced_at: u64,
    sync: Option<BackgroundSync>,
    /// Top of the last layer written, mm.
    last_z: f64,
    /// Lit pixels' bounds over all layers so far: min x, min y, max x, max y.
    bounds: Option<[u32; 4]>,
    buf: Vec<u8>,
}

impl PwsWriter {
    /// Start `path` (written as `path.part` until `finish`) for `header`, which fixes the format,
    /// version, display and the number of layers that will come.
    pub fn create(path: &Path, header: &JobHeader) -> Result<Self, FormatError> {
        let unsupported = |what: String| FormatError::Unsupported { path: path.into(), what };
        let FileFormat { format, version } = header.format;
        if machine(format).is_none() {
            return Err(unsupported(format!("{format} is not a Photon Workshop format")));
        }
        if !super::VERSIONS.contains(&version) {
            return Err(unsupported(format!("{format} has no file version {version}")));
        }
        // The file cannot say how the panel is mirrored: every Anycubic panel shows the image
        // mirrored in x (UVtools' `DisplayMirror` for the format, the PrusaSlicer profiles'
        // `display_mirror_x = 1`), so a job sliced otherwise would print mirrored.
        if !header.mirror_x || header.mirror_y {
            return Err(unsupported(format!(
                "{format} files are shown mirrored in x only; this job is sliced with mirror x {}, mirror y {}",
                header.mirror_x, header.mirror_y
            )));
        }
        let [w, h] = header.resolution_px;
        if w == 0 || h == 0 || (version >= 518 && (w > u16::MAX as u32 || h > u16::MAX as u32)) {
            return Err(unsupported(format!("{format} v{version} cannot hold a {w} × {h} display")));
        }
        let layout = Layout::new(version, header.layers).ok_or_else(|| {
            unsupported(format!("{} layers do not fit a {format} layer table", header.layers))
        })?;
        let part = part_path(path);
        let io = FormatError::io(&part);
        let mut out = BufWriter::with_capacity(1 << 20, File::create(&part).map_err(&io)?);
        // The sections are written at `finish`; until then their place is zeros.
        let start = layout.mark.layer_image as u64;
        std::io::copy(&mut std::io::repeat(0).take(start), &mut out).map_err(&io)?;
        let sync = BackgroundSync::start(out.get_ref());
        drop(io);
        Ok(PwsWriter {
            out,
            part,
            path: path.to_path_buf(),
            created: header.clone(),
            layout,
            entries: Vec::with_capacity(header.layers.min(1 << 20) as usize),
            written: start,
            synced_at: 0,
            sync,
            last_z: 0.0,
            bounds: None,
            buf: Vec::new(),
        })
    }

    /// Append the next layer: its mask quantised to the format's 16 levels and PW0-encoded.
    pub fn write_layer(&mut self, layer: &PrintLayer) -> Result<(), FormatError> {
        self.check_next(layer)?;
        let index = self.entries.len() as u32;
        let encoded = self.layer_encoder().encode_into(index, &layer.mask, std::mem::take(&mut self.buf))?;
        self.append_layer(layer, encoded)
    }

    fn layer_encoder(&self) -> PwsEncoder {
        PwsEncoder {
            path: self.path.clone(),
            format: self.created.format.format,
            aa: self.created.aa,
            resolution: self.created.resolution_px,
        }
    }

    /// Refuse a layer past the layer table's room or one the format cannot express.
    fn check_next(&self, layer: &PrintLayer) -> Result<(), FormatError> {
        let index = self.entries.len() as u32;
        if index >= self.created.layers {
            return Err(FormatError::format(
                &self.path,
                format!("layer {index}: the file was created for {} layers", self.created.layers),
            ));
        }
        if layer.pwm != 255 {
            // The format has no light power field: the printer would expose at full power.
            return Err(FormatError::Unsupported {
                path: self.path.clone(),
                what: format!(
                    "layer {index} asks for light PWM {}; Photon Workshop files have none (full power only)",
                    layer.pwm
                ),
            });
        }
        Ok(())
    }

    /// Append a layer with its encoded data.
    fn append_layer(&mut self, layer: &PrintLayer, encoded: PwsLayer) -> Result<(), FormatError> {
        let index = self.entries.len() as u32;
        let PwsLayer { data, lit, bounds } = encoded;
        if let Some([x0, y0, x1, y1]) = bounds {
            let b = self.bounds.get_or_insert([x0, y0, x1, y1]);
            *b = [b[0].min(x0), b[1].min(y0), b[2].max(x1), b[3].max(y1)];
        }
        if self.written + data.len() as u64 > u32::MAX as u64 {
            return Err(FormatError::format(
                &self.path,
                format!("layer {index}: the file would pass 4 GiB, beyond the format's 32-bit addresses"),
            ));
        }
        let io = FormatError::io(&self.part);
        self.out.write_all(&data).map_err(&io)?;
        let z = layer.z_mm as f64;
        self.entries.push(LayerEntry {
            address: self.written as u32,
            length: data.len() as u32,
            lift_mm: layer.lift_mm,
            lift_speed_mm_s: mm_s(layer.lift_speed_mm_min),
            exposure_s: layer.exposure_s,
            layer_height_mm: (z - self.last_z) as f32,
            nonzero_pixels: lit.min(u32::MAX as u64) as u32,
        });
        self.last_z = z;
        self.written += data.len() as u64;
        self.buf = data;
        if self.written - self.synced_at >= SYNC_EVERY {
            if let Some(s) = &self.sync {
                self.out.flush().map_err(&io)?;
                s.request();
            }
            self.synced_at = self.written;
        }
        Ok(())
    }

    /// The sections before the images for the final `header` and `previews`.
    fn sections(&self, header: &JobHeader, previews: &[RgbImage]) -> Vec<u8> {
        let c = &self.created;
        let FileFormat { format, version } = c.format;
        let s = &header.settings;
        let n = self.entries.len() as u32;
        let [w, h] = c.resolution_px;
        let pitch = [c.display_mm[0] as f64 / w as f64, c.display_mm[1] as f64 / h as f64];
        let mark = &self.layout.mark;
        let mut out = mark.to_bytes();
        let head = Header {
            pixel_size_um: (pitch[0].max(pitch[1]) * 1000.0) as f32,
            layer_height_mm: c.layer_height_mm,
            exposure_s: s.exposure_s,
            wait_before_cure_s: s.light_off_s,
            bottom_exposure_s: s.bottom_exposure_s,
            bottom_layers: s.bottom_layers.min(n) as f32,
            lift_mm: s.lift_mm,
            lift_speed_mm_s: mm_s(s.lift_speed_mm_min),
            retract_speed_mm_s: mm_s(s.retract_speed_mm_min),
            volume_ml: header.volume_mm3 / 1000.0,
            anti_aliasing: c.aa as u32,
            resolution_x: w,
            resolution_y: h,
            weight_g: header.weight_g,
            price: header.price,
            price_currency: b'$' as u32,
            // Each layer's own exposure and lift (bottom and transition layers) are in its entry.
            per_layer_override: 1,
            print_time_s: header.print_time_s.max(0.0).round() as u32,
            transition_layers: s.transition_layers,
            ..Header::default()
        };
        out.extend_from_slice(&head.to_bytes(version));
        out.extend_from_slice(&preview::to_bytes(previews.first()));
        if version >= 515 {
            out.extend_from_slice(&color_table(c.aa));
        }
        let mut p = Put(out);
        p.section("LAYERDEF", 4 + LAYER_ENTRY * n as usize);
        p.u32(n);
        let mut out = p.0;
        for e in &self.entries {
            out.extend_from_slice(&e.to_bytes());
        }
        if version >= 516 {
            let motion = |lift: f32, speed: f32, retract: f32| Motion {
                lift_mm: lift,
                lift_speed_mm_s: mm_s(speed),
                lift2_mm: 0.0,
                lift2_speed_mm_s: mm_s(speed),
                retract_speed_mm_s: mm_s(retract),
                retract2_speed_mm_s: mm_s(retract),
            };
            let extra = Extra {
                bottom: motion(s.bottom_lift_mm, s.bottom_lift_speed_mm_min, s.bottom_retract_speed_mm_min),
                normal: motion(s.lift_mm, s.lift_speed_mm_min, s.retract_speed_mm_min),
            };
            out.extend_from_slice(&extra.to_bytes());
            let m = MachineSection {
                name: c.printer_name.clone(),
                image_format: "pw0Img".into(),
                max_aa: 16,
                property_fields: match version {
                    516 => 1,
                    517 => 7,
                    _ => 15,
                },
                display_mm: c.display_mm,
                z_max_mm: c.z_max_mm,
                max_file_version: format.versions().iter().copied().max().unwrap_or(version),
                background: 6_506_241,
                pixel_um: [(pitch[0] * 1000.0) as f32, (pitch[1] * 1000.0) as f32],
                resolution_px: [w.min(u16::MAX as u32) as u16, h.min(u16::MAX as u32) as u16],
            };
            out.extend_from_slice(&m.to_bytes(version));
        }
        if version >= 517 {
            out.extend_from_slice(&software_block());
            let (min, max) = match self.bounds {
                Some([x0, y0, x1, y1]) => {
                    let mm = |px: u32, k: usize| (px as f64 * pitch[k] - c.display_mm[k] as f64 / 2.0) as f32;
                    ([mm(x0, 0), mm(y0, 1), 0.0], [mm(x1 + 1, 0), mm(y1 + 1, 1), self.last_z as f32])
                }
                None => ([0.0; 3], [0.0, 0.0, self.last_z as f32]),
            };
            out.extend_from_slice(&model_section(min, max));
        }
        if version >= 518 {
            out.extend_from_slice(&sub_images(&self.entries));
        }
        out
    }

    /// Rewrite the sections with `header`'s settings and totals and the preview, sync, and move the
    /// file to its name. The layer count must be the one given at `create`.
    pub fn finish(mut self, header: &JobHeader, previews: &[RgbImage]) -> Result<(), FormatError> {
        let n = self.entries.len() as u32;
        if n != self.created.layers {
            return Err(FormatError::format(
                &self.path,
                format!("the file was created for {} layers and {n} were written", self.created.layers),
            ));
        }
        let sections = self.sections(header, previews);
        debug_assert_eq!(sections.len(), self.layout.mark.layer_image as usize);
        let io = FormatError::io(&self.part);
        self.out.seek(SeekFrom::Start(0)).map_err(&io)?;
        self.out.write_all(&sections).map_err(&io)?;
        self.out.flush().map_err(&io)?;
        if let Some(mut s) = self.sync.take() {
            s.stop();
        }
        self.out.get_ref().sync_all().map_err(&io)?;
        std::fs::rename(&self.part, &self.path).map_err(&io)?;
        Ok(())
    }
}

impl Drop for PwsWriter {
    fn drop(&mut self) {
        // An unfinished writer leaves no partial file behind; after `finish` the part is gone already.
        let _ = std::fs::remove_file(&self.part);
    }
}

/// Encodes masks into one file's PW0 layer data.
#[derive(Clone, Debug)]
struct PwsEncoder {
    path: PathBuf,
    format: Format,
    aa: u8,
    resolution: [u32; 2],
}

/// One layer as [`PwsEncoder`] made it: its data, lit pixels and their bounds.
struct PwsLayer {
    data: Vec<u8>,
    lit: u64,
    bounds: Option<[u32; 4]>,
}

impl PwsEncoder {
    /// Layer `index`'s data, written into `buf` (its capacity reused).
    fn encode_into(&self, index: u32, mask: &[u8], buf: Vec<u8>) -> Result<PwsLayer, FormatError> {
        let fmt = |what: String| FormatError::format(&self.path, format!("layer {index}: {what}"));
        let (format, aa) = (self.format, self.aa);
        let w = self.resolution[0] as u64;
        let mut enc = Pw0Encoder::with_buffer(buf);
        let mut at = 0u64;
        let mut bounds: Option<[u32; 4]> = None;
        goo::decode_runs(mask, |g, n| {
            let level = grey_level(format.stored_grey(aa, g));
            enc.run(level, n);
            if level > 0 {
                let (first, last) = (at, at + n as u64 - 1);
                let (y0, y1) = ((first / w) as u32, (last / w) as u32);
                let (x0, x1) =
                    if y0 == y1 { ((first % w) as u32, (last % w) as u32) } else { (0, w as u32 - 1) };
                let b = bounds.get_or_insert([x0, y0, x1, y1]);
                *b = [b[0].min(x0), b[1].min(y0), b[2].max(x1), b[3].max(y1)];
            }
            at += n as u64;
        })
        .map_err(|e| fmt(format!("its mask: {e}")))?;
        let pixels = w * self.resolution[1] as u64;
        if enc.pixels() != pixels {
            return Err(fmt(format!("its mask covers {} pixels, the display has {pixels}", enc.pixels())));
        }
        let (data, lit) = enc.finish();
        Ok(PwsLayer { data, lit, bounds })
    }
}

impl LayerEncoder for PwsEncoder {
    fn encode(&self, index: u32, mask: &[u8]) -> Result<EncodedLayer, FormatError> {
        let layer = self.encode_into(index, mask, Vec::new())?;
        let bytes = layer.data.len();
        Ok(EncodedLayer::new(layer, bytes))
    }
}

impl JobWriter for PwsWriter {
    fn write_layer(&mut self, layer: &PrintLayer) -> Result<(), FormatError> {
        PwsWriter::write_layer(self, layer)
    }

    fn encoder(&self) -> Option<Box<dyn LayerEncoder>> {
        Some(Box::new(self.layer_encoder()))
    }

    fn write_encoded(&mut self, layer: &PrintLayer, encoded: EncodedLayer) -> Result<(), FormatError> {
        self.check_next(layer)?;
        let Some(l) = encoded.into_inner::<PwsLayer>() else {
            return Err(FormatError::format(&self.path, "a layer encoded for another format".to_string()));
        };
        self.append_layer(layer, l)
    }

    fn finish(self: Box<Self>, header: &JobHeader, previews: &[RgbImage]) -> Result<(), FormatError> {
        PwsWriter::finish(*self, header, previews)
    }
}

/// A Photon Workshop file opened for reading: sections parsed and checked, layer table indexed,
/// layer images decoded on demand.
pub struct PwsReader {
    file: BufReader<File>,
    path: PathBuf,
    len: u64,
    mark: FileMark,
    header: JobHeader,
    entries: Vec<LayerEntry>,
    /// Each layer's top, mm.
    z: Vec<f32>,
    /// Where each preview's pixel data starts, and its size.
    previews: Vec<(u64, u32, u32)>,
    retract_mm_min: f32,
    bottom_retract_mm_min: f32,
}

impl PwsReader {
    /// Open `path` (`named`: the format its extension names), checking every section's address and
    /// length against the file and each layer's data range.
    pub fn open(path: &Path, named: Option<Format>) -> Result<Self, FormatError> {
        let io = FormatError::io(path);
        let f = File::open(path).map_err(&io)?;
        let len = f.metadata().map_err(&io)?.len();
        let mut r = PwsReader {
            file: BufReader::with_capacity(1 << 16, f),
            path: path.to_path_buf(),
            len,
            mark: FileMark::default(),
            header: JobHeader {
                format: FileFormat::new(Format::Pwmx),
                printer_name: String::new(),
                material_name: String::new(),
                resolution_px: [0; 2],
                display_mm: [0.0; 2],
                z_max_mm: 0.0,
                mirror_x: true,
                mirror_y: false,
                layer_height_mm: 0.0,
                layers: 0,
                aa: 1,
                settings: PrintSettings::default(),
                print_time_s: 0.0,
                volume_mm3: 0.0,
                weight_g: 0.0,
                price: 0.0,
            },
            entries: Vec::new(),
            z: Vec::new(),
            previews: Vec::new(),
            retract_mm_min: 0.0,
            bottom_retract_mm_min: 0.0,
        };
        let head = r.read_at(0, len.min(64) as usize, "the file mark")?;
        let mark = FileMark::from_bytes(&head).map_err(|e| r.error(e))?;
        let v = mark.version;
        let hdr = r.section(mark.header, "HEADER", None)?;
        let hd = Header::from_bytes(&hdr).map_err(|e| r.error(format!("at byte {}: {e}", mark.header)))?;
        let [w, h] = [hd.resolution_x, hd.resolution_y];
        if w == 0 || h == 0 {
            return Err(r.error(format!("HEADER (byte {}) gives a {w} × {h} display", mark.header)));
        }
        for (at, name) in [(mark.preview, "PREVIEW"), (if v >= 518 { mark.preview2 } else { 0 }, "PREVIEW2")]
        {
            if at == 0 {
                continue;
            }
            let base = r.read_at(at as u64, SECTION_BASE + preview::FIELDS, name)?;
            let (pw, ph) =
                preview::dimensions(&base, name).map_err(|e| r.error(format!("at byte {at}: {e}")))?;
            let data = at as u64 + (SECTION_BASE + preview::FIELDS) as u64;
            r.check_range(data, pw as u64 * ph as u64 * 2, &format!("{name}'s pixels"))?;
            r.previews.push((data, pw, ph));
        }
        // The layer table: name, length, count, then the entries.
        let at = mark.layer_def;
        let base = r.read_at(at as u64, SECTION_BASE + 4, "LAYERDEF")?;
        let mut g = Get { b: &base, at: 0 };
        let (name, table_len) = g.section();
        let count = g.u32();
        if name != "LAYERDEF" {
            return Err(r.error(format!("the section at byte {at} is named {name:?}, not \"LAYERDEF\"")));
        }
        let want = 4 + LAYER_ENTRY as u64 * count as u64;
        if table_len as u64 != want {
            return Err(
                r.error(format!("LAYERDEF (byte {at}) says {table_len} bytes; {count} layers take {want}"))
            );
        }
        let table_at = at as u64 + (SECTION_BASE + 4) as u64;
        r.check_range(table_at, want - 4, "the LAYERDEF table")?;
        let table = r.read_at(table_at, (want - 4) as usize, "the LAYERDEF table")?;
        let mut z = 0f64;
        for (i, chunk) in table.chunks_exact(LAYER_ENTRY).enumerate() {
            let e = LayerEntry::from_bytes(chunk.try_into().unwrap());
            let entry_at = table_at + (i * LAYER_ENTRY) as u64;
            r.check_range(
                e.address as u64,
                e.length as u64,
                &format!("layer {i}'s data (its LAYERDEF entry at byte {entry_at})"),
            )?;
            z += e.layer_height_mm as f64;
            r.z.push(z as f32);
            r.entries.push(e);
        }
        let (extra, machine_sec) = if v >= 516 {
            let extra = match mark.extra {
                0 => None,
                at => {
                    let b = r.read_at(at as u64, EXTRA, "EXTRA")?;
                    Some(Extra::from_bytes(&b).map_err(|e| r.error(format!("at byte {at}: {e}")))?)
                }
            };
            let machine = match mark.machine {
                0 => None,
                at => {
                    let b = r.section(at, "MACHINE", Some(156))?;
                    Some(MachineSection::from_bytes(&b).map_err(|e| r.error(format!("at byte {at}: {e}")))?)
                }
            };
            (extra, machine)
        } else {
            (None, None)
        };
        // The format: the extension's, else the one whose machine the file names, else by display.
        let by_machine = machine_sec.as_ref().and_then(|m| MACHINES.iter().find(|k| m.name.contains(k.name)));
        let by_display = || MACHINES.iter().find(|k| k.resolution_px == [w, h]);
        let format =
            named.or(by_machine.map(|k| k.format)).or(by_display().map(|k| k.format)).unwrap_or(Format::Pwmx);
        let known: &Machine = machine(format).expect("a Photon Workshop format");
        let first = r.entries.first().copied().unwrap_or_default();
        // Versions before 516 keep the bottom motion only in the bottom layers' entries (UVtools).
        let (bottom_lift, bottom_speed, bottom_retract) = match extra {
            Some(x) => (
                x.bottom.lift_mm + x.bottom.lift2_mm,
                mm_min(x.bottom.lift_speed_mm_s),
                mm_min(x.bottom.retract_speed_mm_s),
            ),
            None => (first.lift_mm, mm_min(first.lift_speed_mm_s), mm_min(hd.retract_speed_mm_s)),
        };
        r.retract_mm_min = mm_min(hd.retract_speed_mm_s);
        r.bottom_retract_mm_min = bottom_retract;
        let (printer_name, display_mm, z_max_mm) = match &machine_sec {
            Some(m) => (m.name.clone(), m.display_mm, m.z_max_mm),
            // Versions before 516 name no machine and give the pixel size only: the model's own
            // panel where the resolution is its own (PrusaSlicer writes 50 µm for every model).
            None if known.resolution_px == [w, h] => (known.name.into(), known.display_mm, known.z_max_mm),
            None => {
                let mm = |px: u32| (px as f64 * hd.pixel_size_um as f64 / 1000.0) as f32;
                (known.name.into(), [mm(w), mm(h)], known.z_max_mm)
            }
        };
        r.header = JobHeader {
            format: FileFormat { format, version: v },
            printer_name,
            material_name: String::new(),
            resolution_px: [w, h],
            display_mm,
            z_max_mm,
            // Not stored: every Anycubic panel is mirrored in x (see `PwsWriter::create`).
            mirror_x: true,
            mirror_y: false,
            layer_height_mm: hd.layer_height_mm,
            layers: count,
            aa: hd.anti_aliasing.clamp(1, 255) as u8,
            settings: PrintSettings {
                bottom_layers: hd.bottom_layers.max(0.0) as u32,
                transition_layers: hd.transition_layers,
                exposure_s: hd.exposure_s,
                bottom_exposure_s: hd.bottom_exposure_s,
                light_off_s: hd.wait_before_cure_s,
                bottom_light_off_s: hd.wait_before_cure_s,
                lift_mm: hd.lift_mm,
                bottom_lift_mm: bottom_lift,
                lift_speed_mm_min: mm_min(hd.lift_speed_mm_s),
                bottom_lift_speed_mm_min: bottom_speed,
                retract_speed_mm_min: r.retract_mm_min,
                bottom_retract_speed_mm_min: bottom_retract,
                pwm: 255,
                bottom_pwm: 255,
            },
            print_time_s: hd.print_time_s as f32,
            volume_mm3: hd.volume_ml * 1000.0,
            weight_g: hd.weight_g,
            price: hd.price,
        };
        r.mark = mark;
        Ok(r)
    }

    fn error(&self, what: impl Into<String>) -> FormatError {
        FormatError::format(&self.path, what)
    }

    /// Fail unless `len` bytes from `at` lie inside the file.
    fn check_range(&self, at: u64, len: u64, what: &str) -> Result<(), FormatError> {
        if at.checked_add(len).is_none_or(|end| end > self.len) {
            return Err(self.error(format!(
                "{what} at byte {at} ({len} bytes) runs past the end of the file ({} bytes)",
                self.len
            )));
        }
        Ok(())
    }

    /// `len` bytes from `at`, checked to lie inside the file.
    fn read_at(&mut self, at: u64, len: usize, what: &str) -> Result<Vec<u8>, FormatError> {
        self.check_range(at, len as u64, what)?;
        let io = FormatError::io(&self.path);
        self.file.seek(SeekFrom::Start(at)).map_err(&io)?;
        let mut b = vec![0u8; len];
        self.file.read_exact(&mut b).map_err(&io)?;
        Ok(b)
    }

    /// A whole named section at `at` whose length field gives its payload (`whole`: `None`) or,
    /// with a minimum, the whole section.
    fn section(&mut self, at: u32, name: &str, whole: Option<usize>) -> Result<Vec<u8>, FormatError> {
        if at == 0 {
            return Err(self.error(format!("the file mark gives no address for {name}")));
        }
        let base = self.read_at(at as u64, SECTION_BASE, name)?;
        let mut g = Get { b: &base, at: 0 };
        let (found, len) = g.section();
        if found != name {
            return Err(self.error(format!("the section at byte {at} is named {found:?}, not {name:?}")));
        }
        let size = match whole {
            None => SECTION_BASE as u64 + len as u64,
            Some(min) => (len as u64).max(min as u64),
        };
        if size > 1 << 20 {
            return Err(self.error(format!("{name} at byte {at} says it has {len} bytes")));
        }
        self.read_at(at as u64, size as usize, name)
    }

    /// The file version and section addresses.
    pub fn file_mark(&self) -> &FileMark {
        &self.mark
    }

    /// The header as the format interface gives it.
    pub fn job_header(&self) -> &JobHeader {
        &self.header
    }

    /// Layer `index`'s table entry.
    pub fn entry(&self, index: u32) -> Result<LayerEntry, FormatError> {
        self.entries
            .get(index as usize)
            .copied()
            .ok_or_else(|| self.error(format!("no layer {index} (the file has {})", self.entries.len())))
    }

    /// Layer `index` without its mask.
    fn settings(&self, index: u32) -> Result<PrintLayer, FormatError> {
        let e = self.entry(index)?;
        let bottom = index < self.header.settings.bottom_layers;
        Ok(PrintLayer {
            index,
            z_mm: self.z[index as usize],
            exposure_s: e.exposure_s,
            light_off_delay_s: self.header.settings.light_off_s,
            lift_mm: e.lift_mm,
            lift_speed_mm_min: mm_min(e.lift_speed_mm_s),
            retract_speed_mm_min: if bottom { self.bottom_retract_mm_min } else { self.retract_mm_min },
            pwm: 255,
            mask: Vec::new(),
        })
    }

    /// Layer `index` with its mask as `.goo` image data, its data checked to cover the display
    /// exactly.
    pub fn read_layer(&mut self, index: u32) -> Result<PrintLayer, FormatError> {
        let mut layer = self.settings(index)?;
        let e = self.entry(index)?;
        let data = self.read_at(e.address as u64, e.length as usize, &format!("layer {index}'s data"))?;
        let [w, h] = self.header.resolution_px;
        let mut runs = Vec::new();
        decode_runs(&data, w as u64 * h as u64, |g, n| runs.push((g, n))).map_err(|err| {
            self.error(format!("layer {index} (data at byte {}, {} bytes): {err}", e.address, e.length))
        })?;
        layer.mask = mask_from_runs(runs);
        Ok(layer)
    }
}

impl LayerSource for PwsReader {
    fn layer_count(&self) -> u32 {
        self.entries.len() as u32
    }

    fn layer(&mut self, index: u32) -> Result<PrintLayer, LayerError> {
        self.read_layer(index).map_err(|e| LayerError { index, reason: e.to_string() })
    }
}

impl JobReader for PwsReader {
    fn header(&self) -> &JobHeader {
        &self.header
    }

    fn previews(&mut self) -> Result<Vec<RgbImage>, FormatError> {
        let mut out = Vec::with_capacity(self.previews.len());
        for (at, w, h) in self.previews.clone() {
            let data = self.read_at(at, (w * h * 2) as usize, "a preview's pixels")?;
            out.push(preview::image(&data, w, h));
        }
        Ok(out)
    }

    fn layer_spans(&self) -> Vec<Range<u64>> {
        self.entries.iter().map(|e| e.address as u64..e.address as u64 + e.length as u64).collect()
    }

    fn layer_settings(&mut self, index: u32) -> Result<PrintLayer, FormatError> {
        self.settings(index)
    }
}
