//! One 8-bit grey PNG per layer, for inspection: runs decoded one row at a time, never a whole bitmap.
//!
//! Uses the `png` crate (the encoder behind `image`) directly, because only its stream writer takes
//! an image row by row.

use super::goo::{decode_runs, RleError};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// Why a layer image could not be written.
#[derive(Debug, thiserror::Error)]
pub enum LayerPngError {
    /// Creating or writing the file failed.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        error: std::io::Error,
    },
    /// The PNG encoder failed.
    #[error("{path}: {error}")]
    Encode {
        /// The file.
        path: PathBuf,
        /// The encoder's error.
        error: png::EncodingError,
    },
    /// The layer's image data is corrupt or does not fill the image.
    #[error("{path}: {error}")]
    Data {
        /// The file.
        path: PathBuf,
        /// What is wrong with the data.
        error: RleError,
    },
}

/// Write a layer's `.goo` image data (`0x55`, chunks, checksum) as a `width` × `height` grey PNG.
pub fn write_layer_png(path: &Path, width: u32, height: u32, image_data: &[u8]) -> Result<(), LayerPngError> {
    let encode = |error| LayerPngError::Encode { path: path.to_path_buf(), error };
    let file = File::create(path).map_err(|error| LayerPngError::Io { path: path.to_path_buf(), error })?;
    let mut enc = png::Encoder::new(BufWriter::with_capacity(1 << 16, file), width, height);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Eight);
    // Masks are mostly long constant runs: the fastest settings compress them well enough.
    enc.set_compression(png::Compression::Fastest);
    enc.set_filter(png::Filter::NoFilter);
    let mut writer = enc.write_header().map_err(encode)?;
    let mut stream = writer.stream_writer().map_err(encode)?;
    let mut row = vec![0u8; width as usize];
    let (mut fill, mut rows, mut failed) = (0usize, 0u32, None);
    let decoded = decode_runs(image_data, |value, len| {
        let mut len = len as usize;
        while len > 0 && failed.is_none() && rows < height {
            let n = len.min(row.len() - fill);
            row[fill..fill + n].fill(value);
            fill += n;
            len -= n;
            if fill == row.len() {
                if let Err(e) = stream.write_all(&row) {
                    failed = Some(e);
                }
                fill = 0;
                rows += 1;
            }
        }
    });
    let data = |error| LayerPngError::Data { path: path.to_path_buf(), error };
    let pixels = decoded.map_err(data)?;
    if let Some(error) = failed {
        return Err(LayerPngError::Io { path: path.to_path_buf(), error });
    }
    let expected = width as u64 * height as u64;
    if pixels != expected {
        return Err(data(RleError::PixelCount { found: pixels, expected }));
    }
    stream.finish().map_err(encode)?;
    writer.finish().map_err(encode)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::slice::format::goo::RleEncoder;

    #[test]
    fn png_holds_the_decoded_pixels() {
        let mut e = RleEncoder::new();
        // 5 × 3: a run crossing a row boundary, then grey, then white to the end.
        e.run(0, 7);
        e.run(128, 2);
        e.run(255, 6);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("l.png");
        write_layer_png(&path, 5, 3, &e.finish()).unwrap();
        let img = image::open(&path).unwrap().to_luma8();
        assert_eq!(img.dimensions(), (5, 3));
        assert_eq!(img.as_raw(), &[0, 0, 0, 0, 0, 0, 0, 128, 128, 255, 255, 255, 255, 255, 255]);
        let mut short = RleEncoder::new();
        short.run(0, 14);
        assert!(matches!(
            write_layer_png(&path, 5, 3, &short.finish()),
            Err(LayerPngError::Data { error: RleError::PixelCount { .. }, .. })
        ));
    }
}
