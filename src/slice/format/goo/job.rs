//! `.goo` behind the format interface: its header as a [`JobHeader`], its previews as images.

use super::*;
use crate::job::{LayerError, PrintLayer};
use crate::slice::format::{
    fit_preview, FileFormat, Format, FormatError, JobHeader, JobReader, JobWriter, PrintSettings,
};
use image::RgbImage;

/// Whether a file's first bytes are a `.goo` header (version, then the magic tag).
pub(crate) fn sniff(head: &[u8]) -> bool {
    head.len() >= 12 && &head[..4] == VERSION && head[4..12] == MAGIC
}

/// One pixel as RGB565: red in the top 5 bits, green the middle 6, blue the low 5.
pub fn rgb565(rgb: [u8; 3]) -> u16 {
    let [r, g, b] = rgb;
    (u16::from(r >> 3) << 11) | (u16::from(g >> 2) << 5) | u16::from(b >> 3)
}

/// An RGB565 pixel widened to 8 bits a channel (low bits repeat the high ones).
pub fn rgb888(p: u16) -> [u8; 3] {
    let (r, g, b) = ((p >> 11) as u8, ((p >> 5) & 0x3f) as u8, (p & 0x1f) as u8);
    [r << 3 | r >> 2, g << 2 | g >> 4, b << 3 | b >> 2]
}

fn image_words(img: &RgbImage, side: usize) -> Vec<u16> {
    fit_preview(img, side as u32, side as u32).pixels().map(|p| rgb565(p.0)).collect()
}

fn words_image(words: &[u16], side: usize) -> RgbImage {
    RgbImage::from_fn(side as u32, side as u32, |x, y| {
        image::Rgb(rgb888(words[y as usize * side + x as usize]))
    })
}

impl GooHeader {
    /// The `.goo` header of a job (previews blank: the writer sets them at `finish`).
    pub fn from_job(h: &JobHeader) -> GooHeader {
        let s = &h.settings;
        GooHeader {
            file_time: file_time_now(),
            printer_name: h.printer_name.clone(),
            printer_type: "MSLA".into(),
            profile_name: h.material_name.clone(),
            anti_aliasing_level: h.aa as u16,
            grey_level: if h.aa > 1 { 1 } else { 0 },
            total_layers: h.layers,
            x_resolution: h.resolution_px[0] as u16,
            y_resolution: h.resolution_px[1] as u16,
            x_mirror: h.mirror_x,
            y_mirror: h.mirror_y,
            x_size_mm: h.display_mm[0],
            y_size_mm: h.display_mm[1],
            z_size_mm: h.z_max_mm,
            layer_thickness_mm: h.layer_height_mm,
            exposure_s: s.exposure_s,
            exposure_delay_mode: false,
            turn_off_time_s: s.light_off_s,
            bottom_exposure_s: s.bottom_exposure_s,
            bottom_layers: s.bottom_layers,
            bottom_lift_mm: s.bottom_lift_mm,
            bottom_lift_speed: s.bottom_lift_speed_mm_min,
            lift_mm: s.lift_mm,
            lift_speed: s.lift_speed_mm_min,
            bottom_retract_mm: s.bottom_lift_mm,
            bottom_retract_speed: s.bottom_retract_speed_mm_min,
            retract_mm: s.lift_mm,
            retract_speed: s.retract_speed_mm_min,
            bottom_pwm: s.bottom_pwm as u16,
            pwm: s.pwm as u16,
            // Per-layer definitions carry each layer's own exposure and motion (transition layers).
            advance_mode: true,
            printing_time_s: h.print_time_s.round() as u32,
            total_volume_mm3: h.volume_mm3,
            total_weight_g: h.weight_g,
            total_price: h.price,
            grey_scale_8bit: true,
            transition_layers: s.transition_layers.min(u16::MAX as u32) as u16,
            ..GooHeader::default()
        }
    }

    /// The header as the format interface gives it.
    pub fn to_job(&self) -> JobHeader {
        JobHeader {
            format: FileFormat::new(Format::Goo),
            printer_name: self.printer_name.clone(),
            material_name: self.profile_name.clone(),
            resolution_px: [self.x_resolution as u32, self.y_resolution as u32],
            display_mm: [self.x_size_mm, self.y_size_mm],
            z_max_mm: self.z_size_mm,
            mirror_x: self.x_mirror,
            mirror_y: self.y_mirror,
            layer_height_mm: self.layer_thickness_mm,
            layers: self.total_layers,
            aa: self.anti_aliasing_level.clamp(1, 255) as u8,
            settings: PrintSettings {
                bottom_layers: self.bottom_layers,
                transition_layers: self.transition_layers as u32,
                exposure_s: self.exposure_s,
                bottom_exposure_s: self.bottom_exposure_s,
                light_off_s: self.turn_off_time_s,
                bottom_light_off_s: self.turn_off_time_s,
                lift_mm: self.lift_mm,
                bottom_lift_mm: self.bottom_lift_mm,
                lift_speed_mm_min: self.lift_speed,
                bottom_lift_speed_mm_min: self.bottom_lift_speed,
                retract_speed_mm_min: self.retract_speed,
                bottom_retract_speed_mm_min: self.bottom_retract_speed,
                pwm: self.pwm.min(255) as u8,
                bottom_pwm: self.bottom_pwm.min(255) as u8,
            },
            print_time_s: self.printing_time_s as f32,
            volume_mm3: self.total_volume_mm3,
            weight_g: self.total_weight_g,
            price: self.total_price,
        }
    }
}

struct GooJobWriter(GooWriter);

impl JobWriter for GooJobWriter {
    fn write_layer(&mut self, layer: &PrintLayer) -> Result<(), FormatError> {
        self.0.write_print_layer(layer)
    }

    fn finish(self: Box<Self>, header: &JobHeader, previews: &[RgbImage]) -> Result<(), FormatError> {
        let mut h = GooHeader::from_job(header);
        if let Some(p) = previews.first() {
            h.small_preview = image_words(p, SMALL_PREVIEW);
        }
        if let Some(p) = previews.get(1) {
            h.big_preview = image_words(p, BIG_PREVIEW);
        }
        self.0.finish(h).map(|_| ())
    }
}

/// A `.goo` writer at `path` for `header`.
pub(crate) fn create(path: &Path, header: &JobHeader) -> Result<Box<dyn JobWriter>, FormatError> {
    Ok(Box::new(GooJobWriter(GooWriter::create(path, GooHeader::from_job(header))?)))
}

struct GooJobReader {
    reader: GooReader,
    header: JobHeader,
}

impl LayerSource for GooJobReader {
    fn layer_count(&self) -> u32 {
        self.reader.layer_count()
    }

    fn layer(&mut self, index: u32) -> Result<PrintLayer, LayerError> {
        LayerSource::layer(&mut self.reader, index)
    }
}

impl JobReader for GooJobReader {
    fn header(&self) -> &JobHeader {
        &self.header
    }

    fn previews(&mut self) -> Result<Vec<RgbImage>, FormatError> {
        let h = self.reader.header();
        Ok(vec![words_image(&h.small_preview, SMALL_PREVIEW), words_image(&h.big_preview, BIG_PREVIEW)])
    }

    fn layer_spans(&self) -> Vec<std::ops::Range<u64>> {
        self.reader.layer_spans()
    }

    fn layer_settings(&mut self, index: u32) -> Result<PrintLayer, FormatError> {
        Ok(self.reader.layer_def(index)?.to_print(index))
    }
}

/// Open the `.goo` (or `.prz`, as `format` says) at `path` behind the format interface.
pub(crate) fn open(path: &Path, format: Format) -> Result<Box<dyn JobReader>, FormatError> {
    let reader = GooReader::open(path)?;
    let mut header = reader.header().to_job();
    header.format = FileFormat::new(format);
    Ok(Box::new(GooJobReader { reader, header }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rgb565_packs_5_6_5_bits_and_widens_back() {
        assert_eq!(rgb565([255, 0, 0]), 0xF800);
        assert_eq!(rgb565([8, 4, 255]), 0x083F);
        assert_eq!(rgb888(0xF800), [255, 0, 0]);
        assert_eq!(rgb888(0xFFFF), [255, 255, 255]);
        for p in [0u16, 0x1234, 0xBEEF, 0xFFFF] {
            assert_eq!(rgb565(rgb888(p)), p);
        }
    }
}
