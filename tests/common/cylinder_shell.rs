//! A reference lampshade built directly, without the lithophane pipeline: a closed cylindrical shell
//! whose wall thickness at each point is given, with the exact unroll (rθ, y) of its inner surface.
//! Tests and the preview bench use it to check the preview against known answers (a fixture: tests
//! reach it as `common::cylinder_shell`, the bench includes this file by `#[path]`).

#![allow(dead_code)] // each includer uses its own part

use lampshade::litho::image::GrayImage;
use lampshade::litho::{mapping, Curve};
use lampshade::mesh::shapes::{at, ring_loop};
use lampshade::mesh::TriMesh;
use lampshade::preview::flatmap::{sample_bilinear, CoverFit, FlatRect};
use lampshade::preview::Optics;
use std::f64::consts::PI;

/// A closed shell and its cut, unrolled inner surface.
#[derive(Clone, Debug)]
pub struct CylinderShell {
    /// The closed, outward-oriented solid: inner wall, outer wall, top and bottom rims.
    pub mesh: TriMesh,
    /// The inner surface cut at the back seam (−z): the seam column appears twice.
    pub inner: TriMesh,
    /// Flat coordinates of each `inner` vertex: (r·θ, y − h/2), θ = 0 at the front, right as seen from
    /// the front; the rectangle is 2πr × h, centred.
    pub flat: Vec<[f64; 2]>,
    /// Intended thickness of each `inner` vertex.
    pub intended: Vec<f64>,
}

/// A shell on the cylinder of radius `r`, height `h` (axis +y, base at y = 0), `segments` columns and
/// `rows` rows, with wall thickness `d(flat point)`. The two copies of a seam vertex take the mean of
/// their two thicknesses, so the outer wall closes without a step.
pub fn cylinder_shell(
    r: f64,
    h: f64,
    segments: usize,
    rows: usize,
    d: &dyn Fn([f64; 2]) -> f64,
) -> CylinderShell {
    let s = segments.max(3);
    let rows = rows.max(1);
    let angle = |j: usize| -PI + 2.0 * PI * j as f64 / s as f64;
    let height = |i: usize| h * i as f64 / rows as f64;
    // Cut inner surface: s + 1 columns.
    let mut inner_pos = Vec::with_capacity((rows + 1) * (s + 1));
    let mut flat = Vec::with_capacity((rows + 1) * (s + 1));
    let mut intended = Vec::with_capacity((rows + 1) * (s + 1));
    for i in 0..=rows {
        let y = height(i);
        let seam = 0.5 * (d([-PI * r, y - h / 2.0]) + d([PI * r, y - h / 2.0]));
        for j in 0..=s {
            let a = angle(j);
            // The seam's second copy is the same point, bit for bit, as a cut makes it.
            let a_pos = if j == s { angle(0) } else { a };
            inner_pos.push(at(r, y, a_pos));
            let q = [r * a, y - h / 2.0];
            flat.push(q);
            intended.push(if j == 0 || j == s { seam } else { d(q) });
        }
    }
    let cut = |i: usize, j: usize| (i * (s + 1) + j) as u32;
    let mut inner_tris = Vec::with_capacity(rows * s * 2);
    for i in 0..rows {
        for j in 0..s {
            let (a, b, c, e) = (cut(i, j), cut(i, j + 1), cut(i + 1, j + 1), cut(i + 1, j));
            inner_tris.push([a, b, c]);
            inner_tris.push([a, c, e]);
        }
    }
    let inner = TriMesh::new(inner_pos, inner_tris);

    // Closed solid by the one ring builder, inner vertices first: down the inner wall, out across
    // the bottom, up the outer wall (at r + d along the radial normal), in across the top.
    let wall = |i: usize, k: usize, outer: bool| {
        let rr = if outer { r + intended[cut(i, k) as usize] } else { r };
        at(rr, height(i), angle(k))
    };
    let mesh = ring_loop(2 * (rows + 1), s, |i, k| {
        if i <= rows {
            wall(rows - i, k, false)
        } else {
            wall(i - rows - 1, k, true)
        }
    });
    CylinderShell { mesh, inner, flat, intended }
}

/// Thickness from an image as the lithophane method assigns it: cover fit onto the 2πr × h rectangle
/// (Eq. 3.6–3.7), bilinear grey, then Eq. 3.8 (`Curve::Linear`) or light linear in grey
/// (`Curve::BeerLambert`).
pub fn image_thickness<'a>(
    image: &'a GrayImage,
    rect: FlatRect,
    optics: Optics,
    curve: Curve,
) -> impl Fn([f64; 2]) -> f64 + 'a {
    let fit = CoverFit::new(image.width, image.height, rect);
    let (gmin, gmax) = mapping::grey_range(image).expect("a usable image");
    let (gmin, gmax) = (gmin as f32, gmax as f32);
    move |q| {
        let g = ((sample_bilinear(image, fit.pixel(q)) - gmin) / (gmax - gmin).max(1e-6)) as f64;
        match curve {
            Curve::Linear => optics.tmin + (optics.tmax - optics.tmin) * (1.0 - g),
            Curve::BeerLambert { transmission_per_mm } => {
                Optics { transmission_per_mm, ..optics }.thickness_for_light(g)
            }
        }
    }
}
