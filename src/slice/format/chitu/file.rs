//! The ChiTu file: written layer by layer to a `.part` file (the header, previews, parameter blocks
//! and layer table reserved ahead of the layers and rewritten at the end) and renamed whole; read
//! with its layer table indexed and every offset checked against the file's length.
//!
//! Written layout: header, large preview (header and data, its worst-case size reserved), small
//! preview, print parameters, slicer info, machine name, (v4) the v4 block, the layer table (each
//! plane's entries after the last's), then the layers in order. A v3/v4 `.ctb` layer is its
//! extended record and its data; a `.cbddlp` / `.photon` layer is its bit planes one after another,
//! as Chitubox interleaves them (mariner's `pyramid.cbddlp` offsets step by four planes a layer).

use super::header::{FileHeader, ParamsV4, PreviewHeader, PrintParams, SlicerInfo};
use super::layer::{LayerDef, LayerDefEx};
use super::rle::{decode_planes, decode_rle7, grey, level, scramble, Rle1Encoder, Rle7Encoder};
use super::*;
use crate::job::{LayerError, LayerSource, PrintLayer};
use crate::slice::format::goo::{decode_runs, RleEncoder};
use crate::slice::format::sync::{BackgroundSync, SYNC_EVERY};
use crate::slice::format::{fit_preview, part_path, FileFormat, PrintSettings};
use image::RgbImage;
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::ops::Range;
use std::path::PathBuf;

/// The scrambling seed the writer uses. Chitubox and UVtools always scramble `.ctb` layers, and
/// a user whose ChiTu board (firmware 4.3.4) refused uv3dp's seed-0 files made them print with a
/// seed among other changes (uv3dp issue 41): seed 0 is legal but not what boards are tested with.
const WRITE_KEY: u32 = 0x4C41_4D50;

/// Where the writer puts each record (fixed at `create`, so layers can be written straight away).
#[derive(Clone, Debug)]
struct Layout {
    /// Each preview's image header, and the bytes reserved for its data after it.
    previews: Vec<(u64, u64)>,
    params_at: u64,
    slicer_at: u64,
    name_at: u64,
    name_room: usize,
    v4_at: Option<u64>,
    table_at: u64,
    layers_at: u64,
}

impl Layout {
    fn new(f: FileFormat, name_len: usize, layers: u32, planes: u32) -> Layout {
        let mut at = HEADER_SIZE as u64;
        let previews = f
            .format
            .preview_sizes()
            .iter()
            .map(|&(w, h)| {
                let room = preview::max_encoded_len(w, h);
                let p = (at, room);
                at += PREVIEW_HEADER_SIZE as u64 + room;
                p
            })
            .collect();
        let params_at = at;
        let slicer_at = params_at + PARAMS_SIZE as u64;
        let name_at = slicer_at + SLICER_SIZE as u64;
        at = name_at + name_len as u64;
        let v4_at = (f.version >= 4).then_some(at);
        if v4_at.is_some() {
            at += PARAMS_V4_SIZE as u64;
        }
        let table_at = at;
        let layers_at = table_at + LAYER_DEF_SIZE as u64 * layers as u64 * planes as u64;
        Layout { previews, params_at, slicer_at, name_at, name_room: name_len, v4_at, table_at, layers_at }
    }
}

/// A layer as written: its settings and where each of its planes' data went.
struct Written {
    settings: PrintLayer,
    planes: Vec<(u64, u32)>,
}

/// Writes a `.ctb`, `.cbddlp` or `.photon` file layer by layer.
pub struct ChituWriter {
    out: BufWriter<File>,
    part: PathBuf,
    path: PathBuf,
    format: FileFormat,
    /// Bit planes a layer (`.cbddlp` / `.photon`: the anti-aliasing level; `.ctb`: 1).
    planes: u32,
    /// Layers announced at `create`: the room the layer table has.
    announced: u32,
    layout: Layout,
    at: u64,
    layers: Vec<Written>,
    encoder: ChituEncoder,
    /// The layer being written: `.ctb` one part, `.cbddlp` / `.photon` one per bit plane.
    parts: Vec<Vec<u8>>,
    synced_at: u64,
    sync: Option<BackgroundSync>,
    finished: bool,
}

fn is_ctb(f: Format) -> bool {
    f == Format::Ctb
}

/// Encodes masks into one file's layer data: `.ctb` scrambled 7-bit runs, or the bit planes.
#[derive(Clone, Debug)]
struct ChituEncoder {
    path: PathBuf,
    format: Format,
    planes: u32,
    pixels: u64,
}

/// One layer's data as [`ChituEncoder`] made it.
struct ChituLayer(Vec<Vec<u8>>);

impl ChituEncoder {
    /// Layer `index`'s data into `parts` (their buffers reused).
    fn encode_into(&self, index: u32, mask: &[u8], parts: &mut Vec<Vec<u8>>) -> Result<(), FormatError> {
        let bad = |what: String| FormatError::format(&self.path, format!("layer {index}: {what}"));
        parts.resize_with(if is_ctb(self.format) { 1 } else { self.planes as usize }, Vec::new);
        let pixels = if is_ctb(self.format) {
            let mut e = Rle7Encoder::with_buffer(std::mem::take(&mut parts[0]));
            let n = decode_runs(mask, |g, len| e.run(level(127, g), len))
                .map_err(|e| bad(format!("its mask does not decode: {e}")))?;
            parts[0] = e.finish();
            scramble(WRITE_KEY, index, &mut parts[0]);
            n
        } else {
            let planes = self.planes;
            let mut enc: Vec<Rle1Encoder> = (0..planes).map(|_| Rle1Encoder::default()).collect();
            let n = decode_runs(mask, |g, len| {
                let k = level(planes, g) as u32;
                // Plane 0 holds the fully lit pixels, the last every pixel lit at all: a reader of
                // plane 0 alone (a board without anti-aliasing) prints the solid part.
                for (j, p) in enc.iter_mut().enumerate() {
                    p.run(k >= planes - j as u32, len);
                }
            });
            for (p, buf) in enc.iter_mut().zip(parts.iter_mut()) {
                p.take(buf);
            }
            n.map_err(|e| bad(format!("its mask does not decode: {e}")))?
        };
        if pixels != self.pixels {
            return Err(bad(format!("its mask covers {pixels} pixels, the display has {}", self.pixels)));
        }
        Ok(())
    }
}

impl LayerEncoder for ChituEncoder {
    fn encode(&self, index: u32, mask: &[u8]) -> Result<EncodedLayer, FormatError> {
        let mut parts = Vec::new();
        self.encode_into(index, mask, &mut parts)?;
        let bytes = parts.iter().map(Vec::len).sum();
        Ok(EncodedLayer::new(ChituLayer(parts), bytes))
    }
}

impl ChituWriter {
    /// Start `path` (written as `path.part` until `finish`) for `header`'s format, display and layer count.
    pub fn create(path: &Path, header: &JobHeader) -> Result<ChituWriter, FormatError> {
        let f = header.format;
        let unsupported = |what: String| FormatError::Unsupported { path: path.into(), what };
        if f.format.family() != super::super::Family::Chitu || !f.format.versions().contains(&f.version) {
            return Err(unsupported(format!("{f} is not a ChiTu layout this module writes")));
        }
        if header.mirror_y {
            return Err(unsupported(format!(
                "{f} records only a left-to-right mirror (its projector type); this printer mirrors top to bottom"
            )));
        }
        let [w, h] = header.resolution_px;
        if w == 0 || h == 0 {
            return Err(FormatError::format(path, format!("the display is {w} × {h} pixels")));
        }
        let aa = header.aa.max(1);
        if aa > 16 {
            return Err(unsupported(format!("anti-aliasing level {aa}: ChiTu files hold 1 to 16")));
        }
        let planes = if is_ctb(f.format) { 1 } else { aa as u32 };
        let layout = Layout::new(f, header.printer_name.len(), header.layers, planes);
        let part = part_path(path);
        let ahead = layout.layers_at;
        let out = {
            let io = FormatError::io(&part);
            let mut out = BufWriter::with_capacity(1 << 20, File::create(&part).map_err(&io)?);
            // Everything before the layers is written at `finish`; zeros hold its place.
            out.get_ref().set_len(ahead).map_err(&io)?;
            out.seek(SeekFrom::Start(ahead)).map_err(&io)?;
            out
        };
        let sync = BackgroundSync::start(out.get_ref());
        Ok(ChituWriter {
            out,
            part,
            path: path.to_path_buf(),
            format: f,
            planes,
            announced: header.layers,
            at: ahead,
            layout,
            layers: Vec::with_capacity(header.layers.min(1 << 20) as usize),
            encoder: ChituEncoder {
                path: path.to_path_buf(),
                format: f.format,
                planes,
                pixels: w as u64 * h as u64,
            },
            parts: Vec::new(),
            synced_at: 0,
            sync,
            finished: false,
        })
    }

    fn has_ext(&self) -> bool {
        is_ctb(self.format.format) && self.format.version >= 3
    }

    fn append(&mut self, layer: &PrintLayer) -> Result<Vec<(u64, u32)>, FormatError> {
        let io = FormatError::io(&self.part);
        let mut planes = Vec::with_capacity(self.planes as usize);
        if is_ctb(self.format.format) {
            let len = self.parts[0].len() as u32;
            if self.has_ext() {
                let def = LayerDef {
                    z_mm: layer.z_mm,
                    exposure_s: layer.exposure_s,
                    light_off_s: layer.light_off_delay_s,
                    data_at: self.at + LAYER_DEF_EX_SIZE as u64,
                    data_len: len,
                    table_size: LAYER_DEF_EX_SIZE as u32,
                };
                let ext = LayerDefEx {
                    def,
                    total_size: LAYER_DEF_EX_SIZE as u32 + len,
                    lift_mm: layer.lift_mm,
                    lift_speed: layer.lift_speed_mm_min,
                    retract_speed: layer.retract_speed_mm_min,
                    pwm: layer.pwm as f32,
                    ..LayerDefEx::default()
                };
                self.out.write_all(&ext.to_bytes()).map_err(&io)?;
                self.at += LAYER_DEF_EX_SIZE as u64;
            }
            self.out.write_all(&self.parts[0]).map_err(&io)?;
            planes.push((self.at, len));
            self.at += len as u64;
        } else {
            for buf in &self.parts {
                self.out.write_all(buf).map_err(&io)?;
                planes.push((self.at, buf.len() as u32));
                self.at += buf.len() as u64;
            }
        }
        Ok(planes)
    }

    /// The layer table entry of `layer`'s plane whose data is at `data`.
    fn table_entry(&self, i: usize, data: (u64, u32)) -> LayerDef {
        let l = &self.layers[i].settings;
        // A `.photon` stores each layer's bottom: the top of the one below, 0 for the first.
        let z_mm = match self.format.format {
            Format::Photon if i == 0 => 0.0,
            Format::Photon => self.layers[i - 1].settings.z_mm,
            _ => l.z_mm,
        };
        LayerDef {
            z_mm,
            exposure_s: l.exposure_s,
            light_off_s: l.light_off_delay_s,
            data_at: data.0,
            data_len: data.1,
            table_size: if self.has_ext() { LAYER_DEF_EX_SIZE } else { LAYER_DEF_SIZE } as u32,
        }
    }

    fn headers(&self, h: &JobHeader, previews: &[PreviewHeader; 2]) -> Vec<(u64, Vec<u8>)> {
        let s = &h.settings;
        let (f, n) = (self.format, self.layers.len() as u32);
        let ctb = is_ctb(f.format);
        let aa = h.aa.max(1);
        let file = FileHeader {
            magic: match (ctb, f.version) {
                (false, _) => MAGIC_CBDDLP,
                (true, 4) => MAGIC_CTB_V4,
                (true, _) => MAGIC_CTB,
            },
            version: f.version,
            bed_mm: [h.display_mm[0], h.display_mm[1], h.z_max_mm],
            total_height_mm: self.layers.last().map_or(0.0, |l| l.settings.z_mm),
            layer_height_mm: h.layer_height_mm,
            exposure_s: s.exposure_s,
            bottom_exposure_s: s.bottom_exposure_s,
            light_off_s: s.light_off_s,
            bottom_layers: s.bottom_layers,
            resolution_px: h.resolution_px,
            large_preview_at: self.layout.previews[0].0 as u32,
            layer_table_at: self.layout.table_at as u32,
            layers: n,
            small_preview_at: self.layout.previews[1].0 as u32,
            print_time_s: h.print_time_s.max(0.0).round() as u32,
            projector: h.mirror_x as u32,
            params_at: self.layout.params_at as u32,
            params_size: PARAMS_SIZE as u32,
            planes: self.planes,
            pwm: s.pwm as u16,
            bottom_pwm: s.bottom_pwm as u16,
            key: if ctb { WRITE_KEY } else { 0 },
            slicer_at: self.layout.slicer_at as u32,
            slicer_size: SLICER_SIZE as u32,
        };
        let params = PrintParams {
            bottom_lift_mm: s.bottom_lift_mm,
            bottom_lift_speed: s.bottom_lift_speed_mm_min,
            lift_mm: s.lift_mm,
            lift_speed: s.lift_speed_mm_min,
            retract_speed: s.retract_speed_mm_min,
            volume_ml: h.volume_mm3 / 1000.0,
            weight_g: h.weight_g,
            cost: h.price,
            bottom_light_off_s: s.bottom_light_off_s,
            light_off_s: s.light_off_s,
            bottom_layers: s.bottom_layers,
        };
        let name = truncated(&h.printer_name, self.layout.name_room);
        let minutes = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs() / 60) as u32;
        let slicer = SlicerInfo {
            machine_name_at: self.layout.name_at as u32,
            machine_name_len: name.len() as u32,
            aa_flag: match (ctb, aa > 1) {
                (true, true) => 0x0f,
                (true, false) => 0x07,
                (false, true) => 0x08,
                (false, false) => 0,
            },
            // Per-layer records are honoured only where this says so (0x10 × version, UVtools).
            per_layer: if ctb { (f.version * 0x10) as u8 } else { 0 },
            timestamp_min: minutes,
            aa_level: aa as u32,
            // The Chitubox versions that wrote these layouts (catibo, UVtools): 1.6.3 and 1.9.0.
            software_version: if f.version >= 4 { 0x0109_0000 } else { 0x0106_0300 },
            transition_layers: s.transition_layers,
            params_v4_at: self.layout.v4_at.unwrap_or(0) as u32,
            ..SlicerInfo::default()
        };
        let mut out = vec![
            (0, file.to_bytes()),
            (self.layout.params_at, params.to_bytes()),
            (self.layout.slicer_at, slicer.to_bytes()),
            (self.layout.name_at, name.as_bytes().to_vec()),
        ];
        for (p, &(at, _)) in previews.iter().zip(&self.layout.previews) {
            out.push((at, p.to_bytes()));
        }
        if let Some(at) = self.layout.v4_at {
            // No disclaimer text: the layout keeps a place for CBD Technology's notice, which is
            // theirs to write, not a field of the print.
            let v4 = ParamsV4 {
                bottom_retract_speed: s.bottom_retract_speed_mm_min,
                last_layer_index: n.saturating_sub(1),
                ..ParamsV4::default()
            };
            out.push((at, v4.to_bytes()));
        }
        out
    }

    fn write_at(&mut self, at: u64, bytes: &[u8]) -> Result<(), FormatError> {
        let io = FormatError::io(&self.part);
        self.out.seek(SeekFrom::Start(at)).map_err(&io)?;
        self.out.write_all(bytes).map_err(&io)
    }

    /// Write the previews, parameter blocks and layer table, sync, and move the file into place.
    fn finish_file(&mut self, header: &JobHeader, images: &[RgbImage]) -> Result<(), FormatError> {
        let part = self.part.clone();
        let io = FormatError::io(&part);
        self.out.flush().map_err(&io)?;
        let sizes = self.format.format.preview_sizes();
        let mut previews = [PreviewHeader::default(); 2];
        for (k, &(w, h)) in sizes.iter().enumerate().take(2) {
            let img = match images.get(k) {
                Some(i) => fit_preview(i, w, h),
                None => RgbImage::new(w, h),
            };
            let data = preview::encode(&img);
            let (at, room) = self.layout.previews[k];
            debug_assert!(data.len() as u64 <= room);
            let data_at = at + PREVIEW_HEADER_SIZE as u64;
            previews[k] =
                PreviewHeader { size: [w, h], data_at: data_at as u32, data_len: data.len() as u32 };
            self.write_at(data_at, &data)?;
        }
        for (at, bytes) in self.headers(header, &previews) {
            self.write_at(at, &bytes)?;
        }
        let n = self.layers.len();
        let mut table = Vec::with_capacity(n * self.planes as usize * LAYER_DEF_SIZE);
        for p in 0..self.planes as usize {
            for i in 0..n {
                table.extend_from_slice(&self.table_entry(i, self.layers[i].planes[p]).to_bytes());
            }
        }
        self.write_at(self.layout.table_at, &table)?;
        self.out.flush().map_err(&io)?;
        if let Some(mut s) = self.sync.take() {
            s.stop();
        }
        self.out.get_ref().sync_all().map_err(&io)?;
        std::fs::rename(&self.part, &self.path).map_err(&io)?;
        self.finished = true;
        Ok(())
    }
}

/// `s` cut to at most `max` bytes at a char boundary.
fn truncated(s: &str, max: usize) -> &str {
    let mut end = s.len().min(max);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    &s[..end]
}

impl JobWriter for ChituWriter {
    fn write_layer(&mut self, layer: &PrintLayer) -> Result<(), FormatError> {
        self.check_next(layer)?;
        let mut parts = std::mem::take(&mut self.parts);
        let encoded = self.encoder.encode_into(layer.index, &layer.mask, &mut parts);
        self.parts = parts;
        encoded?;
        self.append_layer(layer)
    }

    fn encoder(&self) -> Option<Box<dyn LayerEncoder>> {
        Some(Box::new(self.encoder.clone()))
    }

    fn write_encoded(&mut self, layer: &PrintLayer, encoded: EncodedLayer) -> Result<(), FormatError> {
        self.check_next(layer)?;
        let Some(ChituLayer(parts)) = encoded.into_inner() else {
            return Err(FormatError::format(&self.path, "a layer encoded for another format".to_string()));
        };
        self.parts = parts;
        self.append_layer(layer)
    }

    fn finish(mut self: Box<Self>, header: &JobHeader, previews: &[RgbImage]) -> Result<(), FormatError> {
        self.finish_file(header, previews)
    }
}

impl ChituWriter {
    /// Refuse a layer out of order or past the layer table's room.
    fn check_next(&self, layer: &PrintLayer) -> Result<(), FormatError> {
        let i = self.layers.len() as u32;
        if layer.index != i || i >= self.announced {
            return Err(FormatError::format(
                &self.path,
                format!(
                    "layer {} came as layer {i} of the {} the header announced (its layer table has room for those)",
                    layer.index, self.announced
                ),
            ));
        }
        Ok(())
    }

    /// Append the layer whose data is in `parts`, and sync now and then.
    fn append_layer(&mut self, layer: &PrintLayer) -> Result<(), FormatError> {
        let planes = self.append(layer)?;
        self.layers.push(Written { settings: without_mask(layer), planes });
        if self.at - self.synced_at >= SYNC_EVERY {
            if let Some(s) = &self.sync {
                // What is still in the buffer goes with the next request.
                self.out.flush().map_err(FormatError::io(&self.part))?;
                s.request();
            }
            self.synced_at = self.at;
        }
        Ok(())
    }
}

impl Drop for ChituWriter {
    fn drop(&mut self) {
        // An unfinished writer leaves no partial file behind.
        if !self.finished {
            let _ = std::fs::remove_file(&self.part);
        }
    }
}

/// `l` without its mask (not cloned: masks are the bulk of a layer).
fn without_mask(l: &PrintLayer) -> PrintLayer {
    PrintLayer {
        index: l.index,
        z_mm: l.z_mm,
        exposure_s: l.exposure_s,
        light_off_delay_s: l.light_off_delay_s,
        lift_mm: l.lift_mm,
        lift_speed_mm_min: l.lift_speed_mm_min,
        retract_speed_mm_min: l.retract_speed_mm_min,
        pwm: l.pwm,
        mask: Vec::new(),
    }
}

/// A ChiTu file opened for reading: every record read and checked, layers decoded on demand.
pub struct ChituReader {
    file: BufReader<File>,
    path: PathBuf,
    raw: ChituHeader,
    header: JobHeader,
    planes: u32,
    /// Layer table entries, plane by plane (`planes` × layers).
    defs: Vec<LayerDef>,
    /// The extended record of each layer (v3+ `.ctb`), else empty.
    ext: Vec<LayerDefEx>,
    /// The table's z values are the layers' bottoms (a `.photon`: layer 0 at z = 0).
    bottoms: bool,
}

impl ChituReader {
    /// Open `path` (`named`: the format its extension names), reading and checking every record.
    pub fn open(path: &Path, named: Option<Format>) -> Result<ChituReader, FormatError> {
        let io = FormatError::io(path);
        let fmt = |what: String| FormatError::format(path, what);
        let f = File::open(path).map_err(&io)?;
        let len = f.metadata().map_err(&io)?.len();
        let mut file = BufReader::with_capacity(1 << 16, f);
        // Every record is read through this: its place checked against the file's length first.
        let read_at =
            |file: &mut BufReader<File>, at: u64, n: usize, what: &str| -> Result<Vec<u8>, FormatError> {
                if at.checked_add(n as u64).is_none_or(|end| end > len) {
                    return Err(fmt(format!(
                        "{what} at byte {at} ({n} bytes) runs past the end of the file ({len} bytes)"
                    )));
                }
                file.seek(SeekFrom::Start(at)).map_err(&io)?;
                let mut b = vec![0u8; n];
                file.read_exact(&mut b).map_err(&io)?;
                Ok(b)
            };
        if len < HEADER_SIZE as u64 {
            return Err(fmt(format!("{len} bytes is too short for a ChiTu header ({HEADER_SIZE} bytes)")));
        }
        let head = read_at(&mut file, 0, HEADER_SIZE, "the header")?;
        let fh = FileHeader::from_bytes(head.as_slice().try_into().unwrap());
        let unsupported = |what: String| FormatError::Unsupported { path: path.into(), what };
        let format = match fh.magic {
            MAGIC_CBDDLP => named.filter(|&f| f == Format::Photon).unwrap_or(Format::Cbddlp),
            MAGIC_CTB | MAGIC_CTB_V4 => Format::Ctb,
            MAGIC_CTB_ENCRYPTED => {
                return Err(unsupported(
                    "an encrypted .ctb (magic 0x12FD0107): its layout is not read without a legal decision (printer-formats.md §2)"
                        .into(),
                ))
            }
            m => return Err(fmt(format!("magic at byte 0 is {m:#010x}, not a ChiTu file's"))),
        };
        let readable = if format == Format::Ctb { 2..=4 } else { 1..=2 };
        if !readable.contains(&fh.version) {
            return Err(unsupported(format!(
                "version {} at byte 4: this project reads {format} versions {}–{}",
                fh.version,
                readable.start(),
                readable.end()
            )));
        }
        let [w, h] = fh.resolution_px;
        if w == 0 || h == 0 {
            return Err(fmt(format!("the resolution at byte 52 is {w} × {h}")));
        }
        let mut raw = ChituHeader { file: fh.clone(), ..ChituHeader::default() };
        for (k, (at, what)) in [
            (fh.large_preview_at, "the large preview's header"),
            (fh.small_preview_at, "the small preview's header"),
        ]
        .into_iter()
        .enumerate()
        {
            if at == 0 {
                continue;
            }
            let b = read_at(&mut file, at as u64, PREVIEW_HEADER_SIZE, what)?;
            let p = PreviewHeader::from_bytes(b.as_slice().try_into().unwrap());
            if p.data_at as u64 + p.data_len as u64 > len {
                return Err(fmt(format!(
                    "{what} (byte {at}) puts its data at byte {} ({} bytes), past the end of the file ({len} bytes)",
                    p.data_at, p.data_len
                )));
            }
            raw.previews[k] = Some(p);
        }
        if fh.params_at != 0 {
            let b = read_at(&mut file, fh.params_at as u64, PARAMS_SIZE, "the print parameters")?;
            raw.params = Some(PrintParams::from_bytes(b.as_slice().try_into().unwrap()));
        }
        if fh.slicer_at != 0 {
            let b = read_at(&mut file, fh.slicer_at as u64, SLICER_SIZE, "the slicer info")?;
            let s = SlicerInfo::from_bytes(b.as_slice().try_into().unwrap());
            if s.machine_name_len > 0 {
                let what = format!("the machine name (slicer info at byte {})", fh.slicer_at);
                let b = read_at(&mut file, s.machine_name_at as u64, s.machine_name_len as usize, &what)?;
                raw.machine_name = String::from_utf8_lossy(&b).trim_end_matches('\0').to_string();
            }
            raw.slicer = Some(s);
        }
        if format == Format::Ctb && fh.version >= 4 {
            let at = raw.slicer.as_ref().map_or(0, |s| s.params_v4_at);
            if at == 0 {
                return Err(fmt(
                    "a v4 .ctb without the v4 parameter block's address in its slicer info".into()
                ));
            }
            let b = read_at(&mut file, at as u64, PARAMS_V4_SIZE, "the v4 parameter block")?;
            let v4 = ParamsV4::from_bytes(b.as_slice().try_into().unwrap());
            if v4.disclaimer_len > 0 && v4.disclaimer_at as u64 + v4.disclaimer_len as u64 > len {
                return Err(fmt(format!(
                    "the v4 block (byte {at}) puts its notice past the end of the file"
                )));
            }
            raw.v4 = Some(v4);
        }
        // A `.ctb` projects plane 0 only; a `.cbddlp` has one plane per anti-aliasing level
        // (version 1 files leave the count 0: one plane).
        let planes = if format == Format::Ctb { 1 } else { fh.planes.max(1) };
        if planes > 16 {
            return Err(fmt(format!("{planes} bit planes a layer (byte 92): ChiTu files hold 1 to 16")));
        }
        let n = fh.layers as u64;
        let table_len = n * planes as u64 * LAYER_DEF_SIZE as u64;
        if fh.layer_table_at as u64 + table_len > len {
            return Err(fmt(format!(
                "the layer table at byte {} ({n} layers × {planes} planes × 36 bytes) runs past the end of the file ({len} bytes)",
                fh.layer_table_at
            )));
        }
        let table = read_at(&mut file, fh.layer_table_at as u64, table_len as usize, "the layer table")?;
        let defs: Vec<LayerDef> = table.chunks_exact(LAYER_DEF_SIZE).map(LayerDef::from_bytes).collect();
        for (k, d) in defs.iter().enumerate() {
            if d.data_at + d.data_len as u64 > len {
                let (p, i) = (k as u64 / n, k as u64 % n);
                let plane = if planes > 1 { format!(" plane {p}") } else { String::new() };
                return Err(fmt(format!(
                    "layer {i}{plane}: its data at byte {} ({} bytes, table entry at byte {}) runs past the end of the file ({len} bytes)",
                    d.data_at,
                    d.data_len,
                    fh.layer_table_at as u64 + k as u64 * LAYER_DEF_SIZE as u64
                )));
            }
        }
        let mut ext = Vec::new();
        if format == Format::Ctb && fh.version >= 3 {
            ext.reserve(n as usize);
            for (i, d) in defs.iter().enumerate() {
                let what = format!("layer {i}: its extended record");
                let at = d.data_at.checked_sub(LAYER_DEF_EX_SIZE as u64).ok_or_else(|| {
                    fmt(format!("{what} would start before byte 0 (its data is at byte {})", d.data_at))
                })?;
                let b = read_at(&mut file, at, LAYER_DEF_EX_SIZE, &what)?;
                ext.push(LayerDefEx::from_bytes(b.as_slice().try_into().unwrap()));
            }
        }
        let bottoms = defs.first().is_some_and(|d| d.z_mm == 0.0);
        let header = job_header(&raw, format);
        Ok(ChituReader { file, path: path.to_path_buf(), raw, header, planes, defs, ext, bottoms })
    }

    /// Every header record as read.
    pub fn raw_header(&self) -> &ChituHeader {
        &self.raw
    }

    /// Layer `index`'s table entries, one a plane.
    pub fn layer_defs(&self, index: u32) -> Vec<LayerDef> {
        let n = self.raw.file.layers as usize;
        (0..self.planes as usize).map(|p| self.defs[p * n + index as usize]).collect()
    }

    fn check_index(&self, index: u32) -> Result<(), FormatError> {
        if index >= self.raw.file.layers {
            return Err(FormatError::format(
                &self.path,
                format!("no layer {index} (the file has {})", self.raw.file.layers),
            ));
        }
        Ok(())
    }

    fn settings(&self, index: u32) -> PrintLayer {
        let i = index as usize;
        let d = &self.defs[i];
        let s = &self.header.settings;
        let z_mm = if !self.bottoms {
            d.z_mm
        } else if i + 1 < self.raw.file.layers as usize {
            self.defs[i + 1].z_mm
        } else if self.raw.file.total_height_mm > d.z_mm {
            self.raw.file.total_height_mm
        } else {
            d.z_mm + self.raw.file.layer_height_mm
        };
        let bottom = index < s.bottom_layers;
        let pick = |b: f32, n: f32| if bottom { b } else { n };
        let mut l = PrintLayer {
            index,
            z_mm,
            exposure_s: d.exposure_s,
            light_off_delay_s: d.light_off_s,
            lift_mm: pick(s.bottom_lift_mm, s.lift_mm),
            lift_speed_mm_min: pick(s.bottom_lift_speed_mm_min, s.lift_speed_mm_min),
            retract_speed_mm_min: pick(s.bottom_retract_speed_mm_min, s.retract_speed_mm_min),
            pwm: if bottom { s.bottom_pwm } else { s.pwm },
            mask: Vec::new(),
        };
        if let Some(e) = self.ext.get(i) {
            l.lift_mm = e.lift_mm;
            // Chitubox v3 leaves the bottom layers' retract speed 0 in their records (its own
            // stairs.ctb): a speed of 0 is "not set", the header's holds.
            if e.lift_speed > 0.0 {
                l.lift_speed_mm_min = e.lift_speed;
            }
            if e.retract_speed > 0.0 {
                l.retract_speed_mm_min = e.retract_speed;
            }
            l.pwm = e.pwm.round().clamp(0.0, 255.0) as u8;
        }
        l
    }

    /// Layer `index` with its mask, every check done.
    pub fn read_layer(&mut self, index: u32) -> Result<PrintLayer, FormatError> {
        self.check_index(index)?;
        let [w, h] = self.raw.file.resolution_px;
        let pixels = w as u64 * h as u64;
        let defs = self.layer_defs(index);
        let io = FormatError::io(&self.path);
        let mut data = Vec::with_capacity(defs.len());
        for d in &defs {
            self.file.seek(SeekFrom::Start(d.data_at)).map_err(&io)?;
            let mut b = vec![0u8; d.data_len as usize];
            self.file.read_exact(&mut b).map_err(&io)?;
            data.push(b);
        }
        let mut e = RleEncoder::new();
        let bad = |what: String| FormatError::format(&self.path, format!("layer {index}: {what}"));
        if self.header.format.format == Format::Ctb {
            if self.raw.file.key != 0 {
                scramble(self.raw.file.key, index, &mut data[0]);
            }
            decode_rle7(&data[0], pixels, |v, n| e.run(grey(127, v), n))
                .map_err(|x| bad(format!("its data at byte {}: {x}", defs[0].data_at)))?;
        } else {
            let n = self.planes;
            let planes: Vec<&[u8]> = data.iter().map(|d| d.as_slice()).collect();
            decode_planes(&planes, pixels, |c, len| e.run(grey(n, c), len))
                .map_err(|(p, x)| bad(format!("plane {p}: its data at byte {}: {x}", defs[p].data_at)))?;
        }
        Ok(PrintLayer { mask: e.finish(), ..self.settings(index) })
    }
}

/// The interface's header from a file's records.
fn job_header(raw: &ChituHeader, format: Format) -> JobHeader {
    let f = &raw.file;
    let p = raw.params.clone().unwrap_or(PrintParams {
        // Version 1 files have the header's settings only.
        light_off_s: f.light_off_s,
        bottom_light_off_s: f.light_off_s,
        bottom_layers: f.bottom_layers,
        ..PrintParams::default()
    });
    let retract = p.retract_speed;
    let bottom_retract =
        raw.v4.as_ref().map(|v| v.bottom_retract_speed).filter(|&v| v > 0.0).unwrap_or(retract);
    let aa = if format == Format::Ctb { raw.slicer.as_ref().map_or(1, |s| s.aa_level) } else { f.planes };
    // Version 1 has no PWM fields (those bytes are 0): the light is full on.
    let pwm = |v: u16| if f.version < 2 { 255 } else { v.min(255) as u8 };
    JobHeader {
        format: FileFormat { format, version: f.version },
        printer_name: raw.machine_name.clone(),
        material_name: String::new(),
        resolution_px: f.resolution_px,
        display_mm: [f.bed_mm[0], f.bed_mm[1]],
        z_max_mm: f.bed_mm[2],
        mirror_x: f.projector != 0,
        mirror_y: false,
        layer_height_mm: f.layer_height_mm,
        layers: f.layers,
        aa: aa.clamp(1, 16) as u8,
        settings: PrintSettings {
            bottom_layers: f.bottom_layers,
            transition_layers: raw.slicer.as_ref().map_or(0, |s| s.transition_layers),
            exposure_s: f.exposure_s,
            bottom_exposure_s: f.bottom_exposure_s,
            light_off_s: f.light_off_s,
            bottom_light_off_s: p.bottom_light_off_s,
            lift_mm: p.lift_mm,
            bottom_lift_mm: p.bottom_lift_mm,
            lift_speed_mm_min: p.lift_speed,
            bottom_lift_speed_mm_min: p.bottom_lift_speed,
            retract_speed_mm_min: retract,
            bottom_retract_speed_mm_min: bottom_retract,
            pwm: pwm(f.pwm),
            bottom_pwm: pwm(f.bottom_pwm),
        },
        print_time_s: f.print_time_s as f32,
        volume_mm3: p.volume_ml * 1000.0,
        weight_g: p.weight_g,
        price: p.cost,
    }
}

impl LayerSource for ChituReader {
    fn layer_count(&self) -> u32 {
        self.raw.file.layers
    }

    fn layer(&mut self, index: u32) -> Result<PrintLayer, LayerError> {
        self.read_layer(index).map_err(|e| LayerError { index, reason: e.to_string() })
    }
}

impl JobReader for ChituReader {
    fn header(&self) -> &JobHeader {
        &self.header
    }

    fn previews(&mut self) -> Result<Vec<RgbImage>, FormatError> {
        let mut out = Vec::new();
        for (k, p) in self.raw.previews.iter().enumerate() {
            let Some(p) = p else { continue };
            let io = FormatError::io(&self.path);
            self.file.seek(SeekFrom::Start(p.data_at as u64)).map_err(&io)?;
            let mut b = vec![0u8; p.data_len as usize];
            self.file.read_exact(&mut b).map_err(&io)?;
            let img = preview::decode(&b, p.size[0], p.size[1]).map_err(|e| {
                let which = ["large", "small"][k];
                FormatError::format(
                    &self.path,
                    format!("the {which} preview (data at byte {}): {e}", p.data_at),
                )
            })?;
            out.push(img);
        }
        Ok(out)
    }

    fn layer_spans(&self) -> Vec<Range<u64>> {
        // mariner maps a ChiTu board's M4000 byte counter to layers by where each layer's (first
        // plane's) data ends; a layer runs from the previous one's end (the first from its record).
        let n = self.raw.file.layers as usize;
        let ext = if self.ext.is_empty() { 0 } else { LAYER_DEF_EX_SIZE as u64 };
        let mut spans = Vec::with_capacity(n);
        let mut prev_end: Option<u64> = None;
        for d in &self.defs[..n] {
            let own = d.data_at - ext;
            let end = d.data_at + d.data_len as u64;
            let start = prev_end.map_or(own, |e| e.min(own));
            spans.push(start..end);
            prev_end = Some(end);
        }
        spans
    }

    fn layer_settings(&mut self, index: u32) -> Result<PrintLayer, FormatError> {
        self.check_index(index)?;
        Ok(self.settings(index))
    }
}
