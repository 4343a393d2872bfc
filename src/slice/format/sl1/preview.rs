//! The thumbnails: `thumbnail/thumbnail<w>x<h>.png`, RGB PNGs at `Format::preview_sizes`
//! (PrusaSlicer's SL1 profiles: `thumbnails = 400x400,800x480`).

use image::RgbImage;

/// The folder PrusaSlicer puts thumbnails in.
pub const THUMBNAIL_DIR: &str = "thumbnail/";

/// The entry name of a `w` × `h` thumbnail.
pub fn thumbnail_name(w: u32, h: u32) -> String {
    format!("{THUMBNAIL_DIR}thumbnail{w}x{h}.png")
}

/// Whether an entry name is a thumbnail (a PNG in the thumbnail folder).
pub fn is_thumbnail(name: &str) -> bool {
    name.starts_with(THUMBNAIL_DIR) && name.ends_with(".png")
}

/// `img` as an 8-bit RGB PNG.
pub fn encode_thumbnail(img: &RgbImage) -> Result<Vec<u8>, png::EncodingError> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, img.width(), img.height());
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()?.write_image_data(img.as_raw())?;
    Ok(out)
}

/// A thumbnail's PNG (RGB, RGBA, grey: PrusaSlicer's have alpha) as an RGB image.
pub fn decode_thumbnail(bytes: &[u8]) -> Result<RgbImage, image::ImageError> {
    Ok(image::load_from_memory_with_format(bytes, image::ImageFormat::Png)?.to_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thumbnails_keep_their_pixels_and_names() {
        let img = RgbImage::from_fn(40, 24, |x, y| image::Rgb([x as u8 * 6, y as u8 * 10, 77]));
        assert_eq!(decode_thumbnail(&encode_thumbnail(&img).unwrap()).unwrap(), img);
        assert_eq!(thumbnail_name(800, 480), "thumbnail/thumbnail800x480.png");
        assert!(is_thumbnail("thumbnail/thumbnail400x400.png") && !is_thumbnail("job00000.png"));
    }
}
