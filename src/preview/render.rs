//! 3-D views of the closed lampshade lit from inside: each visible point glows with the light its wall
//! lets through (Beer–Lambert, T^d), as the lamp will look switched on in a dark room.

use super::raster::{rasterize, ScreenVertex, NO_FACE};
use crate::mesh::vector::{cross, dot, sub};
use crate::mesh::TriMesh;
use image::{Rgb, RgbImage};
use rayon::prelude::*;

/// Where the camera stands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum View {
    /// In front of the shade (+z), looking at the photo.
    Front,
    /// Behind the shade (−z), looking at the seam.
    BackSeam,
}

/// Colour of the dark room behind the lamp.
pub const BACKGROUND: [u8; 3] = [16, 16, 22];
/// Colour of a point whose wall could not be measured.
pub(crate) const UNMEASURED: [u8; 3] = [230, 0, 200];
/// Warm white of the lamp's bulb, multiplied by the light let through.
const LAMP: [f32; 3] = [255.0, 222.0, 178.0];
/// The camera looks slightly down onto the shade so its top rim reads as a ring.
const ELEVATION_DEG: f64 = 12.0;
/// Vertical field of view.
const FOV_Y_DEG: f64 = 28.0;

/// A perspective camera: eye, orthonormal right/up/forward basis and focal length in pixels.
struct Camera {
    eye: [f64; 3],
    right: [f64; 3],
    up: [f64; 3],
    fwd: [f64; 3],
    focal: f64,
    cx: f64,
    cy: f64,
}

impl Camera {
    /// A camera for `view` that frames every vertex of `mesh` in a `width × height` image.
    fn framing(mesh: &TriMesh, view: View, width: usize, height: usize) -> Self {
        let (lo, hi) = mesh.bounds().unwrap_or(([0.0; 3], [1.0; 3]));
        let centre = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0, (lo[2] + hi[2]) / 2.0];
        let d = sub(hi, lo);
        let radius = (dot(d, d).sqrt() / 2.0).max(1e-6);
        let el = ELEVATION_DEG.to_radians();
        let side = match view {
            View::Front => 1.0,
            View::BackSeam => -1.0,
        };
        // From the eye towards the centre.
        let back = [0.0, el.sin(), side * el.cos()];
        let dist = radius / (FOV_Y_DEG.to_radians() / 2.0).sin() * 1.2;
        let eye = [centre[0] + back[0] * dist, centre[1] + back[1] * dist, centre[2] + back[2] * dist];
        let fwd = [-back[0], -back[1], -back[2]];
        let r = cross(fwd, [0.0, 1.0, 0.0]);
        let rl = dot(r, r).sqrt();
        let right = [r[0] / rl, r[1] / rl, r[2] / rl];
        let up = cross(right, fwd);
        let mut cam = Self { eye, right, up, fwd, focal: 1.0, cx: 0.0, cy: 0.0 };
        // Fit the projected extent of the vertices into 92 % of the image, centred.
        let (mut x0, mut x1, mut y0, mut y1) =
            (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
        for &p in &mesh.positions {
            let (x, y, z) = cam.view(p);
            if z > 1e-9 {
                x0 = x0.min(x / z);
                x1 = x1.max(x / z);
                y0 = y0.min(y / z);
                y1 = y1.max(y / z);
            }
        }
        if !(x1 > x0 && y1 > y0) {
            (x0, x1, y0, y1) = (-1.0, 1.0, -1.0, 1.0);
        }
        cam.focal = 0.92 * (width as f64 / (x1 - x0)).min(height as f64 / (y1 - y0));
        cam.cx = width as f64 / 2.0 - cam.focal * (x0 + x1) / 2.0;
        cam.cy = height as f64 / 2.0 + cam.focal * (y0 + y1) / 2.0;
        cam
    }

    /// Camera-space coordinates (right, up, forward distance).
    fn view(&self, p: [f64; 3]) -> (f64, f64, f64) {
        let q = sub(p, self.eye);
        (dot(q, self.right), dot(q, self.up), dot(q, self.fwd))
    }

    fn project(&self, p: [f64; 3]) -> ScreenVertex {
        let (x, y, z) = self.view(p);
        if z <= 1e-9 {
            return [f32::NAN; 4];
        }
        [
            (self.cx + self.focal * x / z) as f32,
            (self.cy - self.focal * y / z) as f32,
            z as f32,
            (1.0 / z) as f32,
        ]
    }
}

/// Render `mesh` from `view` at `width × height`, each vertex glowing with `light[v]` (light let through
/// relative to the thinnest wall, 0..1; `NaN` where the wall was not measured, drawn in
/// [`UNMEASURED`]). `supersample` × `supersample` samples per pixel smooth the edges.
pub fn render_lit(
    mesh: &TriMesh,
    light: &[f32],
    view: View,
    width: usize,
    height: usize,
    supersample: usize,
) -> RgbImage {
    let s = supersample.max(1);
    let (w, h) = (width * s, height * s);
    let cam = Camera::framing(mesh, view, w, h);
    let verts: Vec<ScreenVertex> = mesh.positions.par_iter().map(|&p| cam.project(p)).collect();
    // Closed solids show only front faces; drawing both sides keeps a holed or open mesh honest.
    let vb = rasterize(w, h, &verts, &mesh.triangles, false);
    // Rim shading: walls seen edge-on dim a little, so the round shape reads (the light itself is T^d).
    let facing: Vec<f32> = (0..mesh.face_count())
        .into_par_iter()
        .map(|f| {
            let [a, b, c] = mesh.corners(f);
            let n = cross(sub(b, a), sub(c, a));
            let l = dot(n, n).sqrt();
            let centre = [(a[0] + b[0] + c[0]) / 3.0, (a[1] + b[1] + c[1]) / 3.0, (a[2] + b[2] + c[2]) / 3.0];
            let to_eye = sub(cam.eye, centre);
            let le = dot(to_eye, to_eye).sqrt();
            if l == 0.0 || le == 0.0 {
                1.0
            } else {
                (0.8 + 0.2 * (dot(n, to_eye) / (l * le)).abs()) as f32
            }
        })
        .collect();
    let hi: Vec<[f32; 3]> = (0..w * h)
        .into_par_iter()
        .map(|i| {
            let f = vb.face[i];
            if f == NO_FACE {
                return BACKGROUND.map(|c| c as f32);
            }
            let t = mesh.triangles[f as usize];
            let wts = vb.weights(i);
            let v =
                wts[0] * light[t[0] as usize] + wts[1] * light[t[1] as usize] + wts[2] * light[t[2] as usize];
            if !v.is_finite() {
                return UNMEASURED.map(|c| c as f32);
            }
            let v = v.clamp(0.0, 1.0) * facing[f as usize];
            LAMP.map(|c| c * v)
        })
        .collect();
    downsample(&hi, width, height, s)
}

/// Box-filter an `s`-times supersampled buffer down to `width × height`.
fn downsample(hi: &[[f32; 3]], width: usize, height: usize, s: usize) -> RgbImage {
    let w = width * s;
    let mut img = RgbImage::new(width as u32, height as u32);
    let k = 1.0 / (s * s) as f32;
    for (y, row) in img.rows_mut().enumerate() {
        for (x, px) in row.enumerate() {
            let mut acc = [0.0f32; 3];
            for dy in 0..s {
                for dx in 0..s {
                    let c = hi[(y * s + dy) * w + x * s + dx];
                    for j in 0..3 {
                        acc[j] += c[j];
                    }
                }
            }
            *px = Rgb(acc.map(|a| (a * k).round().clamp(0.0, 255.0) as u8));
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::shapes;

    #[test]
    fn front_view_of_a_uniform_shade_is_one_glow_on_background() {
        let m = shapes::cylinder(30.0, 60.0, 48, 6);
        let light = vec![0.5f32; m.vertex_count()];
        let img = render_lit(&m, &light, View::Front, 120, 100, 1);
        let centre = img.get_pixel(60, 50).0;
        // Facing the camera: full light, tinted warm.
        assert!((centre[0] as f32 - 0.5 * 255.0).abs() < 20.0, "{centre:?}");
        assert_eq!(img.get_pixel(1, 1).0, BACKGROUND);
        // The silhouette is framed: something is drawn near the left and right borders but not on them.
        let lit_cols: Vec<u32> =
            (0..120).filter(|&x| (0..100).any(|y| img.get_pixel(x, y).0 != BACKGROUND)).collect();
        assert!(lit_cols[0] > 0 && *lit_cols.last().unwrap() < 119);
        assert!(lit_cols.len() > 60);
    }

    #[test]
    fn renders_are_deterministic_and_nan_shows_as_unmeasured() {
        let m = shapes::cylinder(30.0, 60.0, 48, 6);
        let light: Vec<f32> =
            (0..m.vertex_count()).map(|v| if v % 7 == 0 { f32::NAN } else { 0.7 }).collect();
        let a = render_lit(&m, &light, View::BackSeam, 90, 70, 2);
        let b = render_lit(&m, &light, View::BackSeam, 90, 70, 2);
        assert_eq!(a, b);
        let light = vec![f32::NAN; m.vertex_count()];
        let c = render_lit(&m, &light, View::Front, 90, 70, 1);
        assert_eq!(c.get_pixel(45, 35).0, UNMEASURED);
    }
}
