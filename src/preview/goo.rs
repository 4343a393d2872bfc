//! The two preview images of a `.goo` file (spec V1.2 header fields 11 and 13): the front render at
//! 116 × 116 and 290 × 290, RGB565 (red 5 bits, green 6, blue 5), two bytes a pixel, big-endian, rows
//! top first.

use super::render::{render_lit, View};
use super::thickness::{measure_solid, WallProbe};
use super::Optics;
use crate::mesh::TriMesh;
use image::RgbImage;

/// Side of the small preview.
pub const SMALL_SIDE: u32 = 116;
/// Side of the big preview.
pub const BIG_SIDE: u32 = 290;

/// Encoded preview images, ready to be written into a `.goo` header.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GooPreviews {
    /// 116 × 116 RGB565, 2·116·116 bytes.
    pub small: Vec<u8>,
    /// 290 × 290 RGB565, 2·290·290 bytes.
    pub big: Vec<u8>,
}

impl GooPreviews {
    /// The small image as RGB565 values, one per pixel (for a header that writes u16 big-endian).
    pub(crate) fn small_words(&self) -> Vec<u16> {
        words(&self.small)
    }

    /// The big image as RGB565 values, one per pixel.
    pub(crate) fn big_words(&self) -> Vec<u16> {
        words(&self.big)
    }
}

fn words(bytes: &[u8]) -> Vec<u16> {
    bytes.chunks_exact(2).map(|b| u16::from_be_bytes([b[0], b[1]])).collect()
}

/// One pixel as RGB565: red in the top 5 bits, green the middle 6, blue the low 5.
pub(crate) fn rgb565(rgb: [u8; 3]) -> u16 {
    let [r, g, b] = rgb;
    (u16::from(r >> 3) << 11) | (u16::from(g >> 2) << 5) | u16::from(b >> 3)
}

/// Pack an RGB image as big-endian RGB565, rows top first.
pub(crate) fn encode_rgb565(img: &RgbImage) -> Vec<u8> {
    img.pixels().flat_map(|p| rgb565(p.0).to_be_bytes()).collect()
}

/// The `.goo` previews of `mesh` lit from inside, given the light at each vertex (as in
/// [`super::Preview::vertex_light`]).
pub(crate) fn goo_previews_with_light(mesh: &TriMesh, vertex_light: &[f32]) -> GooPreviews {
    let (small, big) = goo_preview_images(mesh, vertex_light);
    GooPreviews { small: encode_rgb565(&small), big: encode_rgb565(&big) }
}

/// The two preview pictures before encoding: (116 × 116, 290 × 290) front renders.
pub fn goo_preview_images(mesh: &TriMesh, vertex_light: &[f32]) -> (RgbImage, RgbImage) {
    let side = |n: u32| render_lit(mesh, vertex_light, View::Front, n as usize, n as usize, 3);
    (side(SMALL_SIDE), side(BIG_SIDE))
}

/// The `.goo` previews of a closed lampshade: measures its wall (ray casting, about a second for a
/// million vertices on two cores), then renders the front lit from inside through `optics`. What is
/// not wall (a fitting's spider, too thick to measure) is drawn dark, as it is under the lamp.
pub fn goo_previews(mesh: &TriMesh, optics: &Optics) -> GooPreviews {
    let probe = WallProbe::new(mesh, 3.0 * optics.tmax + 1.0);
    let light: Vec<f32> = measure_solid(&probe, mesh)
        .per_vertex
        .iter()
        .map(|r| r.map(|d| optics.relative_light(d) as f32).unwrap_or(0.0))
        .collect();
    goo_previews_with_light(mesh, &light)
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    #[test]
    fn rgb565_packs_big_endian_with_5_6_5_bits() {
        let img = RgbImage::from_fn(2, 1, |x, _| if x == 0 { Rgb([255, 0, 0]) } else { Rgb([8, 4, 255]) });
        let b = encode_rgb565(&img);
        assert_eq!(b, vec![0xF8, 0x00, 0b0000_1000, 0b0010_0000 | 0b1_1111]);
        let g = GooPreviews { small: b.clone(), big: b };
        assert_eq!(g.small_words(), vec![0xF800, 0x083F]);
    }
}
