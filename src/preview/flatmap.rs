//! Pictures on the flat rectangle of the unrolled wall: the image's cover-fit crop (Eq. 3.6–3.7), the
//! light the measured wall lets through, the measured thickness and the flattening's area distortion.

use super::raster::{rasterize, ScreenVertex, NO_FACE};
use super::thickness::{vertex_normals, WallProbe};
use crate::litho::image::GrayImage;
use crate::mesh::vector::{cross, dot, sub};
use crate::mesh::TriMesh;
use rayon::prelude::*;

/// The flat rectangle of an unrolled surface: its size and centre in flat mm.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlatRect {
    /// Width L and height D in mm.
    pub size: [f64; 2],
    /// Centre in flat coordinates.
    pub centre: [f64; 2],
}

impl FlatRect {
    /// The bounding rectangle of flat coordinates (the paper's rectangle: it is what the
    /// flattening's boundary constraints span).
    pub fn bounding(flat: &[[f64; 2]]) -> Self {
        let mut lo = [f64::INFINITY; 2];
        let mut hi = [f64::NEG_INFINITY; 2];
        for p in flat {
            for k in 0..2 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        if !(hi[0] > lo[0] && hi[1] > lo[1]) {
            return Self { size: [1.0, 1.0], centre: [0.0, 0.0] };
        }
        Self { size: [hi[0] - lo[0], hi[1] - lo[1]], centre: [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0] }
    }
}

/// How the image covers the flat rectangle, centred (Eq. 3.6–3.7).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CoverFit {
    /// Image pixels per flat mm: α = min(W / L, H / D) (Eq. 3.6).
    pub alpha: f64,
    /// Image size W × H in pixels.
    pub image_size: [f64; 2],
    /// The flat rectangle.
    pub rect: FlatRect,
}

impl CoverFit {
    /// The fit of a `width × height` image onto `rect`.
    pub fn new(width: u32, height: u32, rect: FlatRect) -> Self {
        let (w, h) = (width as f64, height as f64);
        let alpha = (w / rect.size[0]).min(h / rect.size[1]);
        Self { alpha, image_size: [w, h], rect }
    }

    /// Continuous image coordinates (pixel k spans [k, k + 1)) of a flat point (Eq. 3.7 before R()).
    pub fn pixel(&self, p: [f64; 2]) -> [f64; 2] {
        let x = p[0] - self.rect.centre[0];
        let y = p[1] - self.rect.centre[1];
        [x * self.alpha + self.image_size[0] / 2.0, self.image_size[1] / 2.0 - y * self.alpha]
    }

    #[cfg(test)]
    /// The part of the image the rectangle shows: (x0, y0, width, height) in continuous pixels.
    pub(crate) fn crop(&self) -> [f64; 4] {
        let (cw, ch) = (self.rect.size[0] * self.alpha, self.rect.size[1] * self.alpha);
        [(self.image_size[0] - cw) / 2.0, (self.image_size[1] - ch) / 2.0, cw, ch]
    }
}

/// Bilinear grey at continuous pixel coordinates (clamped at the borders).
pub fn sample_bilinear(img: &GrayImage, p: [f64; 2]) -> f32 {
    let x = (p[0] - 0.5).clamp(0.0, img.width as f64 - 1.0);
    let y = (p[1] - 0.5).clamp(0.0, img.height as f64 - 1.0);
    let (x0, y0) = (x.floor() as u32, y.floor() as u32);
    let (x1, y1) = ((x0 + 1).min(img.width - 1), (y0 + 1).min(img.height - 1));
    let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
    let top = img.get(x0, y0) * (1.0 - fx) + img.get(x1, y0) * fx;
    let bot = img.get(x0, y1) * (1.0 - fx) + img.get(x1, y1) * fx;
    top * (1.0 - fy) + bot * fy
}

/// The region `[x0, y0, w, h]` (continuous pixels) of `img` averaged down (box filter over exact
/// pixel overlaps) or spread up to `out_w × out_h`.
pub(crate) fn resample_area(img: &GrayImage, region: [f64; 4], out_w: usize, out_h: usize) -> Vec<f32> {
    let weights = |start: f64, len: f64, n_out: usize, n_src: u32| -> Vec<Vec<(u32, f32)>> {
        (0..n_out)
            .map(|i| {
                let a = start + len * i as f64 / n_out as f64;
                let b = start + len * (i + 1) as f64 / n_out as f64;
                let mut w = Vec::new();
                let k0 = a.floor().max(0.0) as i64;
                let k1 = (b.ceil() as i64).min(n_src as i64);
                for k in k0..k1 {
                    let ov = (b.min(k as f64 + 1.0) - a.max(k as f64)).max(0.0);
                    if ov > 0.0 {
                        w.push((k as u32, (ov / (b - a)) as f32));
                    }
                }
                if w.is_empty() {
                    // Outside the image (cannot happen for a cover-fit crop): nearest edge pixel.
                    w.push(((a.max(0.0) as u32).min(n_src - 1), 1.0));
                }
                w
            })
            .collect()
    };
    let wx = weights(region[0], region[2], out_w, img.width);
    let wy = weights(region[1], region[3], out_h, img.height);
    (0..out_w * out_h)
        .into_par_iter()
        .map(|i| {
            let (x, y) = (i % out_w, i / out_w);
            let mut acc = 0.0f32;
            let mut tot = 0.0f32;
            for &(sy, ay) in &wy[y] {
                for &(sx, ax) in &wx[x] {
                    acc += ay * ax * img.get(sx, sy);
                    tot += ay * ax;
                }
            }
            acc / tot
        })
        .collect()
}

/// A pixel grid laid over the flat rectangle, `mm_per_px` per pixel, y up on the wall = up in the grid.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct FlatGrid {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// The rectangle it covers.
    pub rect: FlatRect,
}

impl FlatGrid {
    /// A grid over `rect` whose larger side has about `long_side` pixels.
    pub fn new(rect: FlatRect, long_side: usize) -> Self {
        let s = rect.size[0].max(rect.size[1]) / long_side.max(1) as f64;
        let width = ((rect.size[0] / s).round() as usize).max(1);
        let height = ((rect.size[1] / s).round() as usize).max(1);
        Self { width, height, rect }
    }

    /// Grid pixel coordinates of a flat point.
    pub fn pixel(&self, p: [f64; 2]) -> [f64; 2] {
        let sx = self.width as f64 / self.rect.size[0];
        let sy = self.height as f64 / self.rect.size[1];
        [
            (p[0] - self.rect.centre[0]) * sx + self.width as f64 / 2.0,
            self.height as f64 / 2.0 - (p[1] - self.rect.centre[1]) * sy,
        ]
    }

    /// Which inner face covers each grid pixel, and where.
    pub(crate) fn rasterize(&self, inner: &TriMesh, flat: &[[f64; 2]]) -> super::raster::VisBuffer {
        let verts: Vec<ScreenVertex> = flat
            .iter()
            .map(|&p| {
                let q = self.pixel(p);
                [q[0] as f32, q[1] as f32, 0.0, 1.0]
            })
            .collect();
        rasterize(self.width, self.height, &verts, &inner.triangles, false)
    }
}

/// Measured wall thickness (mm) at each grid pixel's point on the inner surface, along the surface
/// normal there (interpolated vertex normals); `NaN` off the flat map or where not measured.
pub(crate) fn measured_thickness(
    grid: &FlatGrid,
    inner: &TriMesh,
    flat: &[[f64; 2]],
    probe: &WallProbe,
) -> Vec<f32> {
    let vb = grid.rasterize(inner, flat);
    let normals = vertex_normals(inner);
    (0..grid.width * grid.height)
        .into_par_iter()
        .map(|i| {
            let f = vb.face[i];
            if f == NO_FACE {
                return f32::NAN;
            }
            let t = inner.triangles[f as usize];
            let w = vb.weights(i);
            let mut p = [0.0; 3];
            let mut n = [0.0; 3];
            for k in 0..3 {
                let v = t[k] as usize;
                for j in 0..3 {
                    p[j] += w[k] as f64 * inner.positions[v][j];
                    n[j] += w[k] as f64 * normals[v][j];
                }
            }
            let l = dot(n, n).sqrt();
            if l == 0.0 {
                return f32::NAN;
            }
            probe.thickness(p, [n[0] / l, n[1] / l, n[2] / l]).map(|d| d as f32).unwrap_or(f32::NAN)
        })
        .collect()
}

/// Per inner face: its flat area over its 3-D area, divided by the same ratio for the whole surface
/// (1 = no distortion; Fig. 4 of the paper).
pub(crate) fn area_ratios(inner: &TriMesh, flat: &[[f64; 2]]) -> Vec<f64> {
    let (mut a3, mut a2) = (Vec::with_capacity(inner.face_count()), Vec::with_capacity(inner.face_count()));
    for (f, t) in inner.triangles.iter().enumerate() {
        let [a, b, c] = inner.corners(f);
        let n = cross(sub(b, a), sub(c, a));
        a3.push(dot(n, n).sqrt() / 2.0);
        let [p, q, r] = t.map(|v| flat[v as usize]);
        a2.push(((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])).abs() / 2.0);
    }
    let scale = a3.iter().sum::<f64>() / a2.iter().sum::<f64>().max(f64::MIN_POSITIVE);
    a2.iter().zip(&a3).map(|(f, s)| if *s > 0.0 { f * scale / s } else { 1.0 }).collect()
}

/// Grid image of a per-face value over the flat map (`NaN` off the map).
pub(crate) fn per_face_grid(
    grid: &FlatGrid,
    inner: &TriMesh,
    flat: &[[f64; 2]],
    per_face: &[f64],
) -> Vec<f32> {
    let vb = grid.rasterize(inner, flat);
    vb.face.iter().map(|&f| if f == NO_FACE { f32::NAN } else { per_face[f as usize] as f32 }).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cover_fit_crops_the_long_side_and_centres() {
        // A 300 × 100 mm rectangle on a 1000 × 1000 image: α = min(1000/300, 1000/100) = 3.33 px/mm,
        // so the crop is the full width and a 333-pixel band across the middle.
        let rect = FlatRect { size: [300.0, 100.0], centre: [5.0, 0.0] };
        let fit = CoverFit::new(1000, 1000, rect);
        assert!((fit.alpha - 1000.0 / 300.0).abs() < 1e-12);
        let c = fit.crop();
        assert!(c[0].abs() < 1e-9 && (c[2] - 1000.0).abs() < 1e-9);
        assert!((c[3] - 1000.0 / 3.0).abs() < 1e-9 && (c[1] - (1000.0 - c[3]) / 2.0).abs() < 1e-9);
        // Flat top-left corner lands on the crop's top-left corner (top of the wall = top row).
        let tl = fit.pixel([5.0 - 150.0, 50.0]);
        assert!((tl[0] - c[0]).abs() < 1e-9 && (tl[1] - c[1]).abs() < 1e-9);
    }

    #[test]
    fn area_resample_keeps_the_mean_and_halves_exactly() {
        let img = GrayImage { width: 4, height: 2, pixels: vec![0.0, 1.0, 0.2, 0.4, 1.0, 1.0, 0.6, 0.0] };
        let out = resample_area(&img, [0.0, 0.0, 4.0, 2.0], 2, 1);
        assert!((out[0] - 0.75).abs() < 1e-6 && (out[1] - 0.3).abs() < 1e-6, "{out:?}");
        let up = resample_area(&img, [1.0, 0.0, 1.0, 1.0], 3, 3);
        assert!(up.iter().all(|v| (v - 1.0).abs() < 1e-6));
    }
}
