//! Small shaded views of a part for printer-file previews (the `.goo` header's 116² and 290² images).

use crate::mesh::TriMesh;

/// Render `mesh` (axis +y, front +z) as a `size` × `size` RGB565 image, top row first.
///
/// Orthographic view from the front, 25° above; Lambert shading; a z-buffer so the nearest face wins.
pub fn render_rgb565(mesh: &TriMesh, size: usize) -> Vec<u16> {
    render_sizes(mesh, &[size]).pop().unwrap_or_default()
}

/// Both `.goo` previews (116² and 290²) in one pass over the faces.
pub fn render_goo_previews(mesh: &TriMesh) -> super::GooThumbnails {
    use super::format::goo::{BIG_PREVIEW, SMALL_PREVIEW};
    let mut v = render_sizes(mesh, &[SMALL_PREVIEW, BIG_PREVIEW]);
    let big = v.pop().unwrap_or_default();
    let small = v.pop().unwrap_or_default();
    super::GooThumbnails { small, big }
}

/// One image with its z-buffer.
struct Canvas {
    size: usize,
    img: Vec<u16>,
    depth: Vec<f64>,
}

/// Faces per parallel chunk: each chunk renders into its own canvases, merged in face order.
const FACES_PER_CHUNK: usize = 1 << 17;

/// Render `mesh` at each of `sizes` (see [`render_rgb565`]).
fn render_sizes(mesh: &TriMesh, sizes: &[usize]) -> Vec<Vec<u16>> {
    render_chunked(mesh, sizes, FACES_PER_CHUNK)
}

/// [`render_sizes`] with `per_chunk` faces per parallel chunk.
fn render_chunked(mesh: &TriMesh, sizes: &[usize], per_chunk: usize) -> Vec<Vec<u16>> {
    use rayon::prelude::*;
    let background = rgb565(32, 34, 40);
    let blank = |size: usize| Canvas {
        size,
        img: vec![background; size * size],
        depth: vec![f64::NEG_INFINITY; size * size],
    };
    let Some((lo, hi)) = mesh.bounds() else {
        return sizes.iter().map(|&s| blank(s).img).collect();
    };
    let centre = [0, 1, 2].map(|k| (lo[k] + hi[k]) / 2.0);
    let (s, c) = (25f64.to_radians().sin(), 25f64.to_radians().cos());
    // Tilt about x so the camera (looking down −z) sees the part from above the front. Each vertex
    // is turned once, not once per face that uses it.
    let viewed: Vec<[f64; 3]> = mesh
        .positions
        .par_iter()
        .map(|p| {
            let (x, y, z) = (p[0] - centre[0], p[1] - centre[1], p[2] - centre[2]);
            [x, y * c - z * s, y * s + z * c]
        })
        .collect();
    let radius = viewed.iter().map(|v| v[0].abs().max(v[1].abs())).fold(0.0f64, f64::max).max(1e-9);
    let light: [f64; 3] = {
        let l: [f64; 3] = [-0.4, 0.6, 0.7];
        let n = (l[0] * l[0] + l[1] * l[1] + l[2] * l[2]).sqrt();
        l.map(|v| v / n)
    };
    let chunks: Vec<Vec<Canvas>> = mesh
        .triangles
        .par_chunks(per_chunk.max(1))
        .map(|faces| {
            let mut canvases: Vec<Canvas> = sizes.iter().map(|&s| blank(s)).collect();
            for t in faces {
                let [a, b, cc] = t.map(|i| viewed[i as usize]);
                let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
                let v = [cc[0] - a[0], cc[1] - a[1], cc[2] - a[2]];
                let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
                let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                if len == 0.0 {
                    continue;
                }
                let lambert = ((n[0] * light[0] + n[1] * light[1] + n[2] * light[2]) / len).abs();
                let shade = 0.25 + 0.75 * lambert;
                let colour = rgb565((235.0 * shade) as u8, (200.0 * shade) as u8, (140.0 * shade) as u8);
                for canvas in &mut canvases {
                    draw_face(canvas, [a, b, cc], radius, colour);
                }
            }
            canvases
        })
        .collect();
    // Merge in face order with a strict test, so the first nearest face wins as in one pass.
    let mut it = chunks.into_iter();
    let mut out = it.next().unwrap_or_else(|| sizes.iter().map(|&s| blank(s)).collect());
    for chunk in it {
        for (dst, src) in out.iter_mut().zip(chunk) {
            for i in 0..dst.img.len() {
                if src.depth[i] > dst.depth[i] {
                    dst.depth[i] = src.depth[i];
                    dst.img[i] = src.img[i];
                }
            }
        }
    }
    out.into_iter().map(|c| c.img).collect()
}

/// Draw one viewed face into `canvas` (pixel centres inside the face, nearest wins).
#[inline]
fn draw_face(canvas: &mut Canvas, corners: [[f64; 3]; 3], radius: f64, colour: u16) {
    let size = canvas.size;
    let scale = 0.45 * size as f64 / radius;
    let half = size as f64 / 2.0;
    // Screen coordinates: x right, row down.
    let pts = corners.map(|p| [half + p[0] * scale, half - p[1] * scale, p[2]]);
    let x0 = pts.iter().map(|p| p[0]).fold(f64::INFINITY, f64::min).floor().max(0.0) as usize;
    let x1 = (pts.iter().map(|p| p[0]).fold(f64::NEG_INFINITY, f64::max).ceil() as usize).min(size);
    let y0 = pts.iter().map(|p| p[1]).fold(f64::INFINITY, f64::min).floor().max(0.0) as usize;
    let y1 = (pts.iter().map(|p| p[1]).fold(f64::NEG_INFINITY, f64::max).ceil() as usize).min(size);
    let area =
        (pts[1][0] - pts[0][0]) * (pts[2][1] - pts[0][1]) - (pts[2][0] - pts[0][0]) * (pts[1][1] - pts[0][1]);
    if area.abs() < 1e-12 {
        return;
    }
    for y in y0..y1 {
        for x in x0..x1 {
            let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
            let w = [0, 1, 2].map(|k| {
                let (p, q) = (pts[(k + 1) % 3], pts[(k + 2) % 3]);
                ((q[0] - p[0]) * (py - p[1]) - (q[1] - p[1]) * (px - p[0])) / area
            });
            if w.iter().all(|&wk| wk >= 0.0) {
                let z = w[0] * pts[0][2] + w[1] * pts[1][2] + w[2] * pts[2][2];
                let i = y * size + x;
                if z > canvas.depth[i] {
                    canvas.depth[i] = z;
                    canvas.img[i] = colour;
                }
            }
        }
    }
}

/// Pack 8-bit RGB into RGB565.
pub fn rgb565(r: u8, g: u8, b: u8) -> u16 {
    ((r as u16 >> 3) << 11) | ((g as u16 >> 2) << 5) | (b as u16 >> 3)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ring_fills_the_middle_and_leaves_the_corners() {
        let m = crate::solids::closed_ring(20.0, 2.0, 30.0, 128);
        let img = render_rgb565(&m, 116);
        let bg = rgb565(32, 34, 40);
        assert_eq!(img.len(), 116 * 116);
        assert_eq!(img[0], bg);
        // The front wall covers the image centre.
        assert_ne!(img[58 * 116 + 58], bg);
        let lit = img.iter().filter(|&&p| p != bg).count();
        assert!(lit > 116 * 116 / 4, "{lit}");
    }

    #[test]
    fn previews_rendered_together_and_in_chunks_equal_one_sequential_pass() {
        let m = crate::solids::closed_ring(20.0, 2.0, 30.0, 2048);
        // One chunk is the plain sequential z-buffer; many chunks must merge to the same pixels.
        let sequential = render_chunked(&m, &[116, 290], usize::MAX);
        let chunked = render_chunked(&m, &[116, 290], 1000);
        assert!(m.face_count() > 8 * 1000);
        assert_eq!(sequential, chunked);
        let both = render_goo_previews(&m);
        assert_eq!((both.small, both.big), (sequential[0].clone(), sequential[1].clone()));
        assert_eq!(render_rgb565(&m, 290), sequential[1]);
    }
}
