//! Loading the target photo as a grey image (paper §3.4 grey coefficients), with size limits.
//!
//! The header is read first so an oversized image is refused before any pixel is decoded.

use std::io::Read;
use std::path::{Path, PathBuf};

/// A grey image, row-major from the top row, values in 0..=1 (0 black, 1 white).
#[derive(Clone, Debug, PartialEq)]
pub struct GrayImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width * height` grey values, row 0 at the top.
    pub pixels: Vec<f32>,
}

impl GrayImage {
    /// Grey value at column `x`, row `y`.
    pub fn get(&self, x: u32, y: u32) -> f32 {
        self.pixels[(y as usize) * (self.width as usize) + x as usize]
    }
}

/// Why an image could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    /// The file could not be opened or read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's reason.
        source: std::io::Error,
    },
    /// The content is not an image format we read (or is empty).
    #[error("{}: not an image ({reason})", path.display())]
    NotAnImage {
        /// The file.
        path: PathBuf,
        /// What was found instead.
        reason: String,
    },
    /// More pixels than the configured limit (refused from the header, before decoding).
    #[error("{}: image is {width} × {height} = {} pixels, more than the limit of {limit}", path.display(), *width as u64 * *height as u64)]
    TooLarge {
        /// The file.
        path: PathBuf,
        /// Width from the header.
        width: u32,
        /// Height from the header.
        height: u32,
        /// The pixel limit.
        limit: u64,
    },
    /// The header was fine but the pixel data could not be decoded (corrupt or truncated).
    #[error("{}: cannot decode image: {reason}", path.display())]
    Decode {
        /// The file.
        path: PathBuf,
        /// The decoder's reason.
        reason: String,
    },
}

/// Load PNG, JPEG, WebP, TIFF or BMP (8/16-bit, grey/RGB/RGBA) as grey in 0..1.
///
/// Grey is 0.2989 R + 0.5870 G + 0.1140 B (paper §3.4) on the stored (gamma-encoded) values,
/// alpha composited on white, EXIF orientation applied. Images with more than `max_pixels`
/// pixels are refused from their header.
pub fn load_gray(path: &Path, max_pixels: u64) -> Result<GrayImage, ImageError> {
    let (mut decoder, (width, height)) = open_checked(path, max_pixels)?;
    let decode_err =
        |e: ::image::ImageError| ImageError::Decode { path: path.to_path_buf(), reason: e.to_string() };
    use ::image::ImageDecoder;
    let mut limits = ::image::Limits::default();
    limits.max_image_width = Some(width);
    limits.max_image_height = Some(height);
    // Room for the widest pixel type (RGBA f32) plus decoder scratch.
    limits.max_alloc = Some((width as u64 * height as u64 * 16).max(64 << 20) + (64 << 20));
    decoder.set_limits(limits).map_err(decode_err)?;
    let orientation = decoder.orientation().unwrap_or(::image::metadata::Orientation::NoTransforms);
    let mut img = ::image::DynamicImage::from_decoder(decoder).map_err(decode_err)?;
    img.apply_orientation(orientation);
    Ok(gray_from_dynamic(&img))
}

/// Check that `path` is an image within `max_pixels` from its content and header alone, decoding
/// no pixel: the farm's upload refuses what `load_gray` would, before the job is queued.
pub(crate) fn check_header(path: &Path, max_pixels: u64) -> Result<(u32, u32), ImageError> {
    open_checked(path, max_pixels).map(|(_, size)| size)
}

/// The decoder for `path` with its dimensions, once content (never the extension) and header
/// say it is an image of at most `max_pixels` pixels.
fn open_checked(
    path: &Path,
    max_pixels: u64,
) -> Result<(impl ::image::ImageDecoder, (u32, u32)), ImageError> {
    let io_err = |source| ImageError::Io { path: path.to_path_buf(), source };
    let not_image = |reason: String| ImageError::NotAnImage { path: path.to_path_buf(), reason };
    let mut file = std::fs::File::open(path).map_err(io_err)?;
    let mut head = [0u8; 64];
    let mut n = 0;
    while n < head.len() {
        match file.read(&mut head[n..]).map_err(io_err)? {
            0 => break,
            k => n += k,
        }
    }
    if n == 0 {
        return Err(not_image("empty file".into()));
    }
    // The content decides, never the extension: a text file named .jpg is not a JPEG.
    let format = ::image::guess_format(&head[..n]).map_err(|_| {
        let text = head[..n].iter().all(|b| b.is_ascii_graphic() || b.is_ascii_whitespace());
        not_image(if text { "the file holds text".into() } else { "unknown file signature".into() })
    })?;
    let mut reader = ::image::ImageReader::with_format(
        std::io::BufReader::new(std::fs::File::open(path).map_err(io_err)?),
        format,
    );
    // Header limits are checked by us below, with a clear message; the decoder gets strict ones.
    reader.no_limits();
    let decoder = reader.into_decoder().map_err(|e| match e {
        ::image::ImageError::Unsupported(u) => not_image(u.to_string()),
        other => ImageError::Decode { path: path.to_path_buf(), reason: other.to_string() },
    })?;
    use ::image::ImageDecoder;
    let (width, height) = decoder.dimensions();
    if width as u64 * height as u64 > max_pixels {
        return Err(ImageError::TooLarge { path: path.to_path_buf(), width, height, limit: max_pixels });
    }
    if width == 0 || height == 0 {
        return Err(not_image(format!("{width} × {height} pixels")));
    }
    Ok((decoder, (width, height)))
}

/// Grey per pixel from any decoded image.
fn gray_from_dynamic(img: &::image::DynamicImage) -> GrayImage {
    use ::image::DynamicImage as D;
    let (width, height) = (img.width(), img.height());
    let pixels = match img {
        D::ImageLuma8(b) => gray_from_samples(b.as_raw(), 1, 255.0),
        D::ImageLumaA8(b) => gray_from_samples(b.as_raw(), 2, 255.0),
        D::ImageRgb8(b) => gray_from_samples(b.as_raw(), 3, 255.0),
        D::ImageRgba8(b) => gray_from_samples(b.as_raw(), 4, 255.0),
        D::ImageLuma16(b) => gray_from_samples(b.as_raw(), 1, 65535.0),
        D::ImageLumaA16(b) => gray_from_samples(b.as_raw(), 2, 65535.0),
        D::ImageRgb16(b) => gray_from_samples(b.as_raw(), 3, 65535.0),
        D::ImageRgba16(b) => gray_from_samples(b.as_raw(), 4, 65535.0),
        D::ImageRgb32F(b) => gray_from_samples(b.as_raw(), 3, 1.0),
        D::ImageRgba32F(b) => gray_from_samples(b.as_raw(), 4, 1.0),
        other => {
            let b = other.to_rgba32f();
            gray_from_samples(b.as_raw(), 4, 1.0)
        }
    };
    GrayImage { width, height, pixels }
}

/// Grey from interleaved samples with `channels` (1 L, 2 LA, 3 RGB, 4 RGBA) of full scale `max`.
fn gray_from_samples<T: Copy + Into<f32>>(samples: &[T], channels: usize, max: f32) -> Vec<f32> {
    let inv = 1.0 / max;
    samples
        .chunks_exact(channels)
        .map(|p| {
            let c = |k: usize| p[k].into() * inv;
            let (g, a) = match channels {
                1 => (c(0), 1.0),
                2 => (c(0), c(1)),
                3 => (grey(c(0), c(1), c(2)), 1.0),
                _ => (grey(c(0), c(1), c(2)), c(3)),
            };
            // Alpha composited on white: a transparent pixel lets all light through.
            (a * g + (1.0 - a)).clamp(0.0, 1.0)
        })
        .collect()
}

/// Paper §3.4: h' = 0.2989 R + 0.5870 G + 0.1140 B (normalised inputs give normalised h).
fn grey(r: f32, g: f32, b: f32) -> f32 {
    0.2989 * r + 0.5870 * g + 0.1140 * b
}

#[cfg(test)]
mod tests {
    use super::*;
    use ::image::{ImageBuffer, Luma, LumaA, Rgb, Rgba};

    #[test]
    fn rgb_png_uses_paper_coefficients_and_row_order() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("rgb.png");
        let img = ImageBuffer::from_fn(3, 2, |x, y| match (x, y) {
            (0, 0) => Rgb([255u8, 0, 0]),
            (1, 0) => Rgb([0, 255, 0]),
            (2, 0) => Rgb([0, 0, 255]),
            _ => Rgb([255, 255, 255]),
        });
        img.save(&p).unwrap();
        let g = load_gray(&p, 1_000).unwrap();
        assert_eq!((g.width, g.height), (3, 2));
        assert!((g.get(0, 0) - 0.2989).abs() < 1e-5);
        assert!((g.get(1, 0) - 0.5870).abs() < 1e-5);
        assert!((g.get(2, 0) - 0.1140).abs() < 1e-5);
        assert!((g.get(1, 1) - 1.0).abs() < 1e-3);
    }

    #[test]
    fn alpha_composites_on_white_and_16_bit_keeps_precision() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("rgba.png");
        ImageBuffer::from_fn(2, 1, |x, _| if x == 0 { Rgba([0u8, 0, 0, 0]) } else { Rgba([0, 0, 0, 255]) })
            .save(&p)
            .unwrap();
        let g = load_gray(&p, 100).unwrap();
        assert_eq!(g.pixels, vec![1.0, 0.0]);
        let p16 = d.path().join("g16.png");
        ImageBuffer::from_fn(2, 1, |x, _| Luma([if x == 0 { 1000u16 } else { 40000 }])).save(&p16).unwrap();
        let g = load_gray(&p16, 100).unwrap();
        assert!((g.get(0, 0) - 1000.0 / 65535.0).abs() < 1e-6);
        assert!((g.get(1, 0) - 40000.0 / 65535.0).abs() < 1e-6);
        let pla = d.path().join("la.png");
        ImageBuffer::from_fn(1, 1, |_, _| LumaA([0u8, 128])).save(&pla).unwrap();
        let g = load_gray(&pla, 100).unwrap();
        assert!((g.get(0, 0) - (1.0 - 128.0 / 255.0)).abs() < 1e-6);
    }

    #[test]
    fn other_formats_load() {
        let d = tempfile::tempdir().unwrap();
        let img = ImageBuffer::from_fn(8, 4, |x, y| Rgb([(x * 30) as u8, (y * 60) as u8, 90u8]));
        for ext in ["bmp", "tiff", "jpg", "webp"] {
            let p = d.path().join(format!("t.{ext}"));
            img.save(&p).unwrap();
            let g = load_gray(&p, 100).unwrap_or_else(|e| panic!("{ext}: {e}"));
            assert_eq!((g.width, g.height), (8, 4), "{ext}");
            let want = grey(0.0, 0.0, 90.0 / 255.0);
            // JPEG and lossy WebP change values a little.
            assert!((g.get(0, 0) - want).abs() < 0.05, "{ext}: {} vs {want}", g.get(0, 0));
        }
    }

    #[test]
    fn text_named_jpg_and_empty_and_too_large_are_refused() {
        let d = tempfile::tempdir().unwrap();
        let t = d.path().join("photo.jpg");
        std::fs::write(&t, "this is not a photo\n").unwrap();
        let e = load_gray(&t, 100).unwrap_err().to_string();
        assert!(e.contains("photo.jpg") && e.contains("not an image"), "{e}");
        let empty = d.path().join("empty.png");
        std::fs::write(&empty, "").unwrap();
        assert!(matches!(load_gray(&empty, 100), Err(ImageError::NotAnImage { .. })));
        let p = d.path().join("big.png");
        ImageBuffer::from_fn(20, 10, |_, _| Luma([7u8])).save(&p).unwrap();
        assert!(matches!(load_gray(&p, 199), Err(ImageError::TooLarge { width: 20, height: 10, .. })));
        assert!(load_gray(&p, 200).is_ok());
    }

    /// A PNG whose header claims `w` × `h` grey pixels, followed by a tiny IDAT: cheap to write.
    fn png_header_only(w: u32, h: u32) -> Vec<u8> {
        fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
            out.extend_from_slice(&(data.len() as u32).to_be_bytes());
            let mut crc = crc32fast::Hasher::new();
            crc.update(kind);
            crc.update(data);
            out.extend_from_slice(kind);
            out.extend_from_slice(data);
            out.extend_from_slice(&crc.finalize().to_be_bytes());
        }
        let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
        let mut ihdr = Vec::new();
        ihdr.extend_from_slice(&w.to_be_bytes());
        ihdr.extend_from_slice(&h.to_be_bytes());
        ihdr.extend_from_slice(&[8, 0, 0, 0, 0]);
        chunk(&mut out, b"IHDR", &ihdr);
        chunk(&mut out, b"IDAT", &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01]);
        chunk(&mut out, b"IEND", &[]);
        out
    }

    #[test]
    fn huge_png_is_refused_from_its_header() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("huge.png");
        std::fs::write(&p, png_header_only(40_000, 40_000)).unwrap();
        let e = load_gray(&p, 50_000_000).unwrap_err();
        assert!(matches!(e, ImageError::TooLarge { width: 40_000, height: 40_000, .. }), "{e}");
        // Within the limit the same file gets as far as decoding and fails there, cleanly.
        std::fs::write(&p, png_header_only(64, 64)).unwrap();
        assert!(matches!(load_gray(&p, 50_000_000), Err(ImageError::Decode { .. })));
    }
}
