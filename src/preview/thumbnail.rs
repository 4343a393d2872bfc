//! A job file's preview images: the shade's front lit from inside, at the sizes its format carries.

use super::render::{render_lit, View};
use super::thickness::{measure_solid, WallProbe};
use super::Optics;
use crate::mesh::TriMesh;
use image::RgbImage;

/// Front renders of `mesh` lit from inside at each size (width, height), given the light at each
/// vertex (as in [`super::Preview::vertex_light`]).
pub fn file_previews_with_light(mesh: &TriMesh, vertex_light: &[f32], sizes: &[(u32, u32)]) -> Vec<RgbImage> {
    sizes
        .iter()
        .map(|&(w, h)| render_lit(mesh, vertex_light, View::Front, w as usize, h as usize, 3))
        .collect()
}

/// The previews of a closed lampshade at `sizes`: measures its wall (ray casting, about a second for
/// a million vertices on two cores), then renders the front lit from inside through `optics`. What
/// is not wall (a fitting's spider, too thick to measure) is drawn dark, as it is under the lamp.
pub fn file_previews(mesh: &TriMesh, optics: &Optics, sizes: &[(u32, u32)]) -> Vec<RgbImage> {
    let probe = WallProbe::new(mesh, 3.0 * optics.tmax + 1.0);
    let light: Vec<f32> = measure_solid(&probe, mesh)
        .per_vertex
        .iter()
        .map(|r| r.map(|d| optics.relative_light(d) as f32).unwrap_or(0.0))
        .collect();
    file_previews_with_light(mesh, &light, sizes)
}
