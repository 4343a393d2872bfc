//! Small shaded views of a part for printer-file previews (the `.goo` header's 116² and 290² images).

use crate::mesh::TriMesh;

/// Render `mesh` (axis +y, front +z) as a `size` × `size` RGB565 image, top row first.
///
/// Orthographic view from the front, 25° above; Lambert shading; a z-buffer so the nearest face wins.
pub fn render_rgb565(mesh: &TriMesh, size: usize) -> Vec<u16> {
    let background = rgb565(32, 34, 40);
    let mut img = vec![background; size * size];
    let Some((lo, hi)) = mesh.bounds() else { return img };
    let centre = [0, 1, 2].map(|k| (lo[k] + hi[k]) / 2.0);
    let (s, c) = (25f64.to_radians().sin(), 25f64.to_radians().cos());
    // Tilt about x so the camera (looking down −z) sees the part from above the front.
    let view = |p: [f64; 3]| {
        let (x, y, z) = (p[0] - centre[0], p[1] - centre[1], p[2] - centre[2]);
        [x, y * c - z * s, y * s + z * c]
    };
    let radius = mesh
        .positions
        .iter()
        .map(|&p| {
            let v = view(p);
            v[0].abs().max(v[1].abs())
        })
        .fold(0.0f64, f64::max)
        .max(1e-9);
    let scale = 0.45 * size as f64 / radius;
    let half = size as f64 / 2.0;
    let mut depth = vec![f64::NEG_INFINITY; size * size];
    let light: [f64; 3] = {
        let l: [f64; 3] = [-0.4, 0.6, 0.7];
        let n = (l[0] * l[0] + l[1] * l[1] + l[2] * l[2]).sqrt();
        l.map(|v| v / n)
    };
    for f in 0..mesh.face_count() {
        let [a, b, cc] = mesh.corners(f).map(view);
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
        // Screen coordinates: x right, row down.
        let pts = [a, b, cc].map(|p| [half + p[0] * scale, half - p[1] * scale, p[2]]);
        let x0 = pts.iter().map(|p| p[0]).fold(f64::INFINITY, f64::min).floor().max(0.0) as usize;
        let x1 = (pts.iter().map(|p| p[0]).fold(f64::NEG_INFINITY, f64::max).ceil() as usize).min(size);
        let y0 = pts.iter().map(|p| p[1]).fold(f64::INFINITY, f64::min).floor().max(0.0) as usize;
        let y1 = (pts.iter().map(|p| p[1]).fold(f64::NEG_INFINITY, f64::max).ceil() as usize).min(size);
        let area = (pts[1][0] - pts[0][0]) * (pts[2][1] - pts[0][1])
            - (pts[2][0] - pts[0][0]) * (pts[1][1] - pts[0][1]);
        if area.abs() < 1e-12 {
            continue;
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
                    if z > depth[i] {
                        depth[i] = z;
                        img[i] = colour;
                    }
                }
            }
        }
    }
    img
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
        let m = crate::slice::solids::closed_ring(20.0, 2.0, 30.0, 128);
        let img = render_rgb565(&m, 116);
        let bg = rgb565(32, 34, 40);
        assert_eq!(img.len(), 116 * 116);
        assert_eq!(img[0], bg);
        // The front wall covers the image centre.
        assert_ne!(img[58 * 116 + 58], bg);
        let lit = img.iter().filter(|&&p| p != bg).count();
        assert!(lit > 116 * 116 / 4, "{lit}");
    }
}
