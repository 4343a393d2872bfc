//! Geometry the tests measure with, written independently of the library's.
#![allow(dead_code)] // each test file uses its own subset

use lampshade::mesh::TriMesh;

/// Distance from `p` to triangle `t` (Ericson's closest-point regions).
pub fn point_triangle_distance(p: [f64; 3], t: [[f64; 3]; 3]) -> f64 {
    let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let [a, b, c] = t;
    let (ab, ac, ap) = (sub(b, a), sub(c, a), sub(p, a));
    let (d1, d2) = (dot(ab, ap), dot(ac, ap));
    let at = |q: [f64; 3]| dot(sub(p, q), sub(p, q)).sqrt();
    let lerp = |x: [f64; 3], y: [f64; 3], s: f64| [x[0] + s * y[0], x[1] + s * y[1], x[2] + s * y[2]];
    if d1 <= 0.0 && d2 <= 0.0 {
        return at(a);
    }
    let bp = sub(p, b);
    let (d3, d4) = (dot(ab, bp), dot(ac, bp));
    if d3 >= 0.0 && d4 <= d3 {
        return at(b);
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return at(lerp(a, ab, d1 / (d1 - d3)));
    }
    let cp = sub(p, c);
    let (d5, d6) = (dot(ab, cp), dot(ac, cp));
    if d6 >= 0.0 && d5 <= d6 {
        return at(c);
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return at(lerp(a, ac, d2 / (d2 - d6)));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return at(lerp(b, sub(c, b), (d4 - d3) / ((d4 - d3) + (d5 - d6))));
    }
    let den = 1.0 / (va + vb + vc);
    let (v, w) = (vb * den, vc * den);
    at([a[0] + ab[0] * v + ac[0] * w, a[1] + ab[1] * v + ac[1] * w, a[2] + ab[2] * v + ac[2] * w])
}

/// Largest distance from a spread of `points` (up to 400) to the surface `mesh`: exact while it is
/// under 1 mm, infinite for a point with no face within 1 mm. Faces are bucketed in 1 mm cells, so a
/// 4M-face input costs one pass, not one per point.
pub fn max_distance_to(points: &[[f64; 3]], mesh: &TriMesh) -> f64 {
    const CELL: f64 = 1.0;
    let key = |p: [f64; 3]| p.map(|c| (c / CELL).floor() as i64);
    let mut cells: std::collections::HashMap<[i64; 3], Vec<u32>> = std::collections::HashMap::new();
    for f in 0..mesh.face_count() {
        let c = mesh.corners(f);
        let lo = key([0, 1, 2].map(|k| c[0][k].min(c[1][k]).min(c[2][k])));
        let hi = key([0, 1, 2].map(|k| c[0][k].max(c[1][k]).max(c[2][k])));
        for x in lo[0]..=hi[0] {
            for y in lo[1]..=hi[1] {
                for z in lo[2]..=hi[2] {
                    cells.entry([x, y, z]).or_default().push(f as u32);
                }
            }
        }
    }
    let step = (points.len() / 400).max(1);
    points
        .iter()
        .step_by(step)
        .map(|&p| {
            let [x, y, z] = key(p);
            // Every face within one cell of p touches one of the 27 cells around it.
            let mut best = f64::INFINITY;
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        for &f in cells.get(&[x + dx, y + dy, z + dz]).into_iter().flatten() {
                            best = best.min(point_triangle_distance(p, mesh.corners(f as usize)));
                        }
                    }
                }
            }
            if best <= CELL {
                best
            } else {
                f64::INFINITY
            }
        })
        .fold(0.0, f64::max)
}

/// Where the ray o + t·d (t > 0) meets triangle `tri` (Möller–Trumbore), if it does.
pub fn ray_triangle(o: [f64; 3], d: [f64; 3], tri: [[f64; 3]; 3]) -> Option<f64> {
    let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    };
    let (e1, e2) = (sub(tri[1], tri[0]), sub(tri[2], tri[0]));
    let p = cross(d, e2);
    let det = dot(e1, p);
    if det.abs() < 1e-14 {
        return None;
    }
    let s = sub(o, tri[0]);
    let u = dot(s, p) / det;
    let q = cross(s, e1);
    let v = dot(d, q) / det;
    if u < -1e-9 || v < -1e-9 || u + v > 1.0 + 1e-9 {
        return None;
    }
    let t = dot(e2, q) / det;
    (t > 1e-9).then_some(t)
}
