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

/// Pack an RGB image as big-endian RGB565, rows top first.
pub fn encode_rgb565(img: &RgbImage) -> Vec<u8> {
    let mut out = Vec::with_capacity(2 * img.width() as usize * img.height() as usize);
    for p in img.pixels() {
        let [r, g, b] = p.0;
        let v = (u16::from(r >> 3) << 11) | (u16::from(g >> 2) << 5) | u16::from(b >> 3);
        out.extend_from_slice(&v.to_be_bytes());
    }
    out
}

/// The `.goo` previews of `mesh` lit from inside, given the light at each vertex (as in
/// [`super::Preview::vertex_light`]).
pub fn goo_previews_with_light(mesh: &TriMesh, vertex_light: &[f32]) -> GooPreviews {
    let (small, big) = goo_preview_images(mesh, vertex_light);
    GooPreviews { small: encode_rgb565(&small), big: encode_rgb565(&big) }
}

/// The two preview pictures before encoding: (116 × 116, 290 × 290) front renders.
pub fn goo_preview_images(mesh: &TriMesh, vertex_light: &[f32]) -> (RgbImage, RgbImage) {
    let side = |n: u32| render_lit(mesh, vertex_light, View::Front, n as usize, n as usize, 3);
    (side(SMALL_SIDE), side(BIG_SIDE))
}

/// The `.goo` previews of a closed lampshade: measures its wall (ray casting, about a second for a
/// million vertices on two cores), then renders the front lit from inside through `optics`.
pub fn goo_previews(mesh: &TriMesh, optics: &Optics) -> GooPreviews {
    let probe = WallProbe::new(mesh, 3.0 * optics.tmax + 1.0);
    let light: Vec<f32> = measure_solid(&probe, mesh)
        .per_vertex
        .iter()
        .map(|r| r.map(|d| optics.relative_light(d) as f32).unwrap_or(f32::NAN))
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
    }
}
