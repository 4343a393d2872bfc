//! A software triangle rasteriser with a z-buffer, writing a visibility buffer (face and barycentric
//! coordinates per pixel) that the views then shade. Deterministic: each band of rows draws its
//! triangles in face order with a strict depth test, whatever the thread count.

use rayon::prelude::*;

/// Rows per band; bands are drawn in parallel.
const BAND_ROWS: usize = 16;

/// Marks a pixel no face covers.
pub(crate) const NO_FACE: u32 = u32::MAX;

/// A vertex on screen: pixel x (right), pixel y (down), depth (smaller is nearer) and 1/w for
/// perspective-correct interpolation (1 for orthographic or 2-D drawing).
pub(crate) type ScreenVertex = [f32; 4];

/// Per pixel: the nearest face and where on it.
#[derive(Clone, Debug)]
pub(crate) struct VisBuffer {
    /// Nearest face, [`NO_FACE`] where empty.
    pub face: Vec<u32>,
    /// Perspective-correct barycentric weights of the face's second and third corner.
    pub bary: Vec<[f32; 2]>,
}

impl VisBuffer {
    /// Barycentric weights of all three corners at pixel `i`.
    pub(crate) fn weights(&self, i: usize) -> [f32; 3] {
        let [b1, b2] = self.bary[i];
        [1.0 - b1 - b2, b1, b2]
    }
}

/// Draw `tris` (indices into `verts`) into a `width × height` buffer. Pixel centres sit at
/// (x + 0.5, y + 0.5). With `cull_back`, faces wound clockwise on screen are skipped. Triangles with a
/// non-finite vertex or one behind the camera (1/w ≤ 0) are skipped.
pub(crate) fn rasterize(
    width: usize,
    height: usize,
    verts: &[ScreenVertex],
    tris: &[[u32; 3]],
    cull_back: bool,
) -> VisBuffer {
    let bands = height.div_ceil(BAND_ROWS).max(1);
    // Per face: the band range it touches (empty range for skipped faces); parallel, then binned.
    let ranges: Vec<(u32, u32)> = tris
        .par_iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| verts[i as usize]);
            if !(a.iter().chain(&b).chain(&c)).all(|x| x.is_finite())
                || a[3] <= 0.0
                || b[3] <= 0.0
                || c[3] <= 0.0
            {
                return (0, 0);
            }
            let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
            // y grows downward, so a counter-clockwise face (seen from the viewer) has negative area.
            if area == 0.0 || (cull_back && area > 0.0) {
                return (0, 0);
            }
            let y0 = a[1].min(b[1]).min(c[1]).floor().max(0.0);
            let y1 = a[1].max(b[1]).max(c[1]).ceil().min(height as f32);
            let x0 = a[0].min(b[0]).min(c[0]);
            let x1 = a[0].max(b[0]).max(c[0]);
            if y1 <= y0 || x1 < 0.0 || x0 > width as f32 {
                return (0, 0);
            }
            let b0 = (y0 as usize) / BAND_ROWS;
            let b1 = ((y1 as usize).saturating_sub(1)) / BAND_ROWS + 1;
            (b0 as u32, b1.min(bands) as u32)
        })
        .collect();
    let mut counts = vec![0usize; bands + 1];
    for &(b0, b1) in &ranges {
        for b in b0..b1 {
            counts[b as usize + 1] += 1;
        }
    }
    for b in 0..bands {
        counts[b + 1] += counts[b];
    }
    let mut fill = counts.clone();
    let mut binned = vec![0u32; counts[bands]];
    for (f, &(b0, b1)) in ranges.iter().enumerate() {
        for b in b0..b1 {
            binned[fill[b as usize]] = f as u32;
            fill[b as usize] += 1;
        }
    }

    let n = width * height;
    let mut depth = vec![f32::INFINITY; n];
    let mut face = vec![NO_FACE; n];
    let mut bary = vec![[0.0f32; 2]; n];
    let band_px = BAND_ROWS * width;
    depth
        .par_chunks_mut(band_px.max(1))
        .zip(face.par_chunks_mut(band_px.max(1)))
        .zip(bary.par_chunks_mut(band_px.max(1)))
        .enumerate()
        .for_each(|(band, ((depth, face), bary))| {
            let row0 = band * BAND_ROWS;
            let rows = depth.len() / width.max(1);
            for &f in &binned[counts[band]..counts[band + 1]] {
                let t = tris[f as usize];
                draw_triangle(width, row0, rows, verts, t, f, depth, face, bary);
            }
        });
    VisBuffer { face, bary }
}

/// Draw one triangle into the rows `row0..row0 + rows` of the buffer (slices hold just those rows).
#[allow(clippy::too_many_arguments)]
fn draw_triangle(
    width: usize,
    row0: usize,
    rows: usize,
    verts: &[ScreenVertex],
    t: [u32; 3],
    f: u32,
    depth: &mut [f32],
    face: &mut [u32],
    bary: &mut [[f32; 2]],
) {
    let [a, b, c] = t.map(|i| verts[i as usize]);
    let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
    let inv_area = 1.0 / area;
    let xmin = a[0].min(b[0]).min(c[0]).floor().max(0.0) as usize;
    let xmax = (a[0].max(b[0]).max(c[0]).ceil().max(0.0) as usize).min(width);
    let ymin = (a[1].min(b[1]).min(c[1]).floor().max(row0 as f32) as usize).max(row0);
    let ymax = (a[1].max(b[1]).max(c[1]).ceil().max(0.0) as usize).min(row0 + rows);
    for y in ymin..ymax {
        let py = y as f32 + 0.5;
        let line = (y - row0) * width;
        for x in xmin..xmax {
            let px = x as f32 + 0.5;
            // Normalised edge functions: the screen-space barycentrics of a, b, c.
            let w1 = ((px - a[0]) * (c[1] - a[1]) - (py - a[1]) * (c[0] - a[0])) * inv_area;
            let w2 = ((b[0] - a[0]) * (py - a[1]) - (b[1] - a[1]) * (px - a[0])) * inv_area;
            let w0 = 1.0 - w1 - w2;
            if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                continue;
            }
            let z = w0 * a[2] + w1 * b[2] + w2 * c[2];
            let i = line + x;
            if z < depth[i] {
                depth[i] = z;
                face[i] = f;
                let (p0, p1, p2) = (w0 * a[3], w1 * b[3], w2 * c[3]);
                let s = 1.0 / (p0 + p1 + p2);
                bary[i] = [p1 * s, p2 * s];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_triangles_tile_a_square_without_gaps_and_nearer_wins() {
        // A 10×10 square from (2,2) to (12,12), drawn as two triangles; a nearer small triangle on top.
        let verts = vec![
            [2.0, 2.0, 5.0, 1.0],
            [12.0, 2.0, 5.0, 1.0],
            [12.0, 12.0, 5.0, 1.0],
            [2.0, 12.0, 5.0, 1.0],
            [3.0, 3.0, 1.0, 1.0],
            [6.0, 3.0, 1.0, 1.0],
            [3.0, 6.0, 1.0, 1.0],
        ];
        // Counter-clockwise as seen by the viewer = negative area with y down.
        let tris = vec![[0, 3, 2], [0, 2, 1], [4, 6, 5]];
        let vb = rasterize(20, 40, &verts, &tris, true);
        let covered = vb.face.iter().filter(|&&f| f != NO_FACE).count();
        assert_eq!(covered, 100);
        assert_eq!(vb.face[3 * 20 + 3], 2);
        assert!(vb.face[11 * 20 + 4] == 0 || vb.face[11 * 20 + 4] == 1);
        assert_eq!(vb.face[20 + 1], NO_FACE);
        // The same faces wound the other way are culled.
        let flipped: Vec<[u32; 3]> = tris.iter().map(|t| [t[0], t[2], t[1]]).collect();
        let vb = rasterize(20, 40, &verts, &flipped, true);
        assert!(vb.face.iter().all(|&f| f == NO_FACE));
        let vb = rasterize(20, 40, &verts, &flipped, false);
        assert_eq!(vb.face.iter().filter(|&&f| f != NO_FACE).count(), 100);
    }

    #[test]
    fn barycentrics_reproduce_pixel_position() {
        let verts = vec![[0.0, 0.0, 1.0, 1.0], [0.0, 30.0, 1.0, 1.0], [30.0, 0.0, 1.0, 1.0]];
        let vb = rasterize(32, 32, &verts, &[[0, 1, 2]], false);
        for y in 0..32 {
            for x in 0..32 {
                let i = y * 32 + x;
                if vb.face[i] == 0 {
                    let w = vb.weights(i);
                    let px = w[1] * 0.0 + w[2] * 30.0;
                    let py = w[1] * 30.0;
                    assert!((px - (x as f32 + 0.5)).abs() < 1e-3 && (py - (y as f32 + 0.5)).abs() < 1e-3);
                }
            }
        }
    }
}
