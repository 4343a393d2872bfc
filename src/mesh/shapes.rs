//! Surfaces made of rings about +y (the paper's axis), front facing +z, normals outward: the one
//! ring builder ([`ring_loop`] for closed solids, [`revolve`] for open bands) that the slicer's and
//! the preview's test solids are built with too.

use super::TriMesh;
use std::f64::consts::TAU;

/// Revolve a profile of (radius, height) points about +y into an open surface of `segments` columns.
///
/// Consecutive profile points are joined by `rows_per_span` rows of quads, each split into two
/// triangles; faces point away from the axis. Needs ≥ 2 points, ≥ 3 segments, radii > 0.
pub fn revolve(profile: &[(f64, f64)], segments: usize, rows_per_span: usize) -> TriMesh {
    assert!(profile.len() >= 2 && segments >= 3 && rows_per_span >= 1);
    let mut rings: Vec<(f64, f64)> = Vec::new();
    for w in profile.windows(2) {
        let ((r0, h0), (r1, h1)) = (w[0], w[1]);
        for k in 0..rows_per_span {
            let t = k as f64 / rows_per_span as f64;
            rings.push((r0 + (r1 - r0) * t, h0 + (h1 - h0) * t));
        }
    }
    rings.push(*profile.last().unwrap());
    let rising = profile.last().unwrap().1 > profile[0].1;
    // Angle 0 at the front (+z); the seam region (−z) sits mid-row, as in real exports.
    ring_mesh(rings.len(), segments, Rings::Open { rising }, |i, j| {
        let (r, h) = rings[i];
        at(r, h, TAU * j as f64 / segments as f64)
    })
}

/// The point at radius `r`, height `y`, angle `a` (0 at +z, increasing counter-clockwise from +y).
pub fn at(r: f64, y: f64, a: f64) -> [f64; 3] {
    [r * a.sin(), y, r * a.cos()]
}

/// A closed solid from a loop of rings of `segments` points each: ring `i` joins ring `i + 1` and
/// the last joins the first; `point(i, j)` is ring `i`'s point `j`, `j` counter-clockwise seen from +y.
///
/// Faces point outward when the rings walk the profile counter-clockwise in the (radius, y)
/// half-plane (up the outside, in across the top, down the inside, out across the bottom).
pub fn ring_loop(rings: usize, segments: usize, point: impl Fn(usize, usize) -> [f64; 3]) -> TriMesh {
    assert!(rings >= 3 && segments >= 3);
    ring_mesh(rings, segments, Rings::Closed, point)
}

/// Whether the last ring joins the first.
enum Rings {
    /// An open band; `rising` when the rings go up +y (else faces are turned to stay outward).
    Open { rising: bool },
    /// A closed loop of rings.
    Closed,
}

/// Rings of `segments` points joined by quads split in two, faces outward (see [`ring_loop`]).
fn ring_mesh(
    rings: usize,
    segments: usize,
    kind: Rings,
    point: impl Fn(usize, usize) -> [f64; 3],
) -> TriMesh {
    let mut positions = Vec::with_capacity(rings * segments);
    for i in 0..rings {
        for j in 0..segments {
            positions.push(point(i, j));
        }
    }
    let (strips, flip) = match kind {
        Rings::Open { rising } => (rings - 1, !rising),
        Rings::Closed => (rings, false),
    };
    let idx = |i: usize, j: usize| ((i % rings) * segments + j % segments) as u32;
    let mut triangles = Vec::with_capacity(strips * segments * 2);
    for i in 0..strips {
        for j in 0..segments {
            let (a, b, c, d) = (idx(i, j), idx(i, j + 1), idx(i + 1, j + 1), idx(i + 1, j));
            // With j counter-clockwise seen from +y and rings rising, (a, b, c) faces outward.
            if flip {
                triangles.push([a, c, b]);
                triangles.push([a, d, c]);
            } else {
                triangles.push([a, b, c]);
                triangles.push([a, c, d]);
            }
        }
    }
    TriMesh::new(positions, triangles)
}

/// An open cylinder of radius `r` and height `h`, base at y = 0.
pub fn cylinder(r: f64, h: f64, segments: usize, rows: usize) -> TriMesh {
    revolve(&[(r, 0.0), (r, h)], segments, rows)
}

/// An open cone frustum from radius `r0` at y = 0 to `r1` at y = `h`.
pub fn cone(r0: f64, r1: f64, h: f64, segments: usize, rows: usize) -> TriMesh {
    revolve(&[(r0, 0.0), (r1, h)], segments, rows)
}

/// A zone of a sphere of radius `r` between heights `y0` and `y1` (|y| < r), centred at the origin.
pub fn sphere_zone(r: f64, y0: f64, y1: f64, segments: usize, rows: usize) -> TriMesh {
    let profile: Vec<(f64, f64)> = (0..=rows)
        .map(|k| {
            let y = y0 + (y1 - y0) * k as f64 / rows as f64;
            ((r * r - y * y).sqrt(), y)
        })
        .collect();
    revolve(&profile, segments, 1)
}

/// A vase: radius `r` modulated by a smooth bulge and neck along its height `h`.
pub fn vase(r: f64, h: f64, segments: usize, rows: usize) -> TriMesh {
    let profile: Vec<(f64, f64)> = (0..=rows)
        .map(|k| {
            let t = k as f64 / rows as f64;
            let bulge = 1.0 + 0.25 * (std::f64::consts::PI * t).sin() - 0.12 * (TAU * t).sin();
            (r * bulge, h * t)
        })
        .collect();
    revolve(&profile, segments, 1)
}

/// A pendant drum: an open cylinder of radius `r` and height `h` with a flat ring `ring` mm wide at
/// its top, reaching in toward the axis (the top rim is the ring's inner edge).
pub fn drum(r: f64, h: f64, ring: f64, segments: usize, rows: usize) -> TriMesh {
    assert!(ring > 0.0 && ring < r);
    // The ring's rows in proportion to its width, so its faces are about as tall as the wall's.
    let ring_rows = ((rows as f64 * ring / h).round() as usize).max(1);
    let mut m = revolve(&[(r, 0.0), (r, h)], segments, rows);
    let top = revolve(&[(r, h), (r - ring, h)], segments, ring_rows);
    let n = m.positions.len() as u32 - segments as u32;
    // The ring's first ring of points is the wall's last: share it.
    let first_new = m.positions.len() as u32;
    m.positions.extend_from_slice(&top.positions[segments..]);
    let map = |v: u32| if (v as usize) < segments { n + v } else { first_new + v - segments as u32 };
    // `revolve` turns faces of a span that does not rise; this one is level, so set them outward
    // (up, continuing the wall's orientation) explicitly.
    m.triangles.extend(top.triangles.iter().map(|t| {
        let [a, b, c] = t.map(map);
        [a, c, b]
    }));
    m
}

/// A bell: radius `r` at the bottom, flaring there and narrowing to 0.4 r at the top over height `h`.
pub fn bell(r: f64, h: f64, segments: usize, rows: usize) -> TriMesh {
    let profile: Vec<(f64, f64)> = (0..=rows)
        .map(|k| {
            let t = k as f64 / rows as f64;
            (r * (0.4 + 0.6 * (1.0 - t).powi(2) + 0.06 * (std::f64::consts::PI * t).sin()), h * t)
        })
        .collect();
    revolve(&profile, segments, 1)
}

/// A panelled prism: `sides` flat panels (a regular polygon of circumradius `r`) over height `h`,
/// about `segments` columns in all (the same number on each panel, a column at every corner).
pub fn prism(r: f64, h: f64, sides: usize, segments: usize, rows: usize) -> TriMesh {
    assert!(sides >= 3 && rows >= 1 && r > 0.0 && h > 0.0);
    let per = (segments / sides).max(1);
    let cols = per * sides;
    let corner = |s: usize| at(r, 0.0, TAU * (s % sides) as f64 / sides as f64);
    ring_mesh(rows + 1, cols, Rings::Open { rising: true }, |i, j| {
        let (s, t) = (j / per, (j % per) as f64 / per as f64);
        let (a, b) = (corner(s), corner(s + 1));
        [a[0] + (b[0] - a[0]) * t, h * i as f64 / rows as f64, a[2] + (b[2] - a[2]) * t]
    })
}

/// A non-rotational band: radius `r` with three lobes that twist with height, over height `h`.
///
/// Cross-sections stay star-shaped about the axis (lobe depth 15 %), so faces still point away
/// from the axis; the same column/row layout and orientation as [`revolve`].
pub fn freeform(r: f64, h: f64, segments: usize, rows: usize) -> TriMesh {
    assert!(segments >= 3 && rows >= 1 && r > 0.0 && h > 0.0);
    let mut positions = Vec::with_capacity((rows + 1) * segments);
    for i in 0..=rows {
        let t = i as f64 / rows as f64;
        for j in 0..segments {
            let a = TAU * j as f64 / segments as f64;
            let rad =
                r * (1.0 + 0.15 * (3.0 * a + 2.0 * t).cos()) * (1.0 + 0.2 * (std::f64::consts::PI * t).sin());
            positions.push([rad * a.sin(), h * t, 0.8 * rad * a.cos()]);
        }
    }
    let idx = |i: usize, j: usize| (i * segments + j % segments) as u32;
    let mut triangles = Vec::with_capacity(rows * segments * 2);
    for i in 0..rows {
        for j in 0..segments {
            let (a, b, c, d) = (idx(i, j), idx(i, j + 1), idx(i + 1, j + 1), idx(i + 1, j));
            triangles.push([a, b, c]);
            triangles.push([a, c, d]);
        }
    }
    TriMesh::new(positions, triangles)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cylinder_normals_point_outward() {
        let m = cylinder(10.0, 20.0, 32, 4);
        for f in 0..m.face_count() {
            let [a, b, c] = m.corners(f);
            let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
            let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
            let centre = [(a[0] + b[0] + c[0]) / 3.0, (a[2] + b[2] + c[2]) / 3.0];
            assert!(n[0] * centre[0] + n[2] * centre[1] > 0.0, "face {f} points inward");
        }
        assert_eq!(m.vertex_count(), 32 * 5);
    }

    #[test]
    fn freeform_normals_point_outward_and_it_is_not_round() {
        let m = freeform(40.0, 60.0, 48, 12);
        for f in 0..m.face_count() {
            let [a, b, c] = m.corners(f);
            let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
            let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
            let centre = [(a[0] + b[0] + c[0]) / 3.0, (a[2] + b[2] + c[2]) / 3.0];
            assert!(n[0] * centre[0] + n[2] * centre[1] > 0.0, "face {f} points inward");
        }
        let radii: Vec<f64> = m.positions[..48].iter().map(|p| (p[0] * p[0] + p[2] * p[2]).sqrt()).collect();
        let (lo, hi) = radii.iter().fold((f64::MAX, 0.0f64), |(lo, hi), &r| (lo.min(r), hi.max(r)));
        assert!(hi / lo > 1.3, "radius {lo}..{hi}: should not be a surface of revolution");
    }
}
