//! Closed solids of revolution about +y built in code: a ring and a lithophane-like lampshade shell.
//!
//! Tests and benchmarks slice these instead of files, so they do not depend on mesh I/O.

use crate::mesh::TriMesh;
use std::f64::consts::{PI, TAU};

/// A closed solid from a loop of rings of `segments` points each: ring `i` joins ring `i + 1` and
/// the last joins the first. `point(i, j)` gives ring `i`'s point at angle `TAU * j / segments`.
///
/// Faces point outward when the rings walk the profile counter-clockwise in the (radius, y)
/// half-plane (up the outside, in across the top, down the inside, out across the bottom).
pub fn ring_loop(rings: usize, segments: usize, point: impl Fn(usize, f64) -> [f64; 3]) -> TriMesh {
    assert!(rings >= 3 && segments >= 3);
    let mut positions = Vec::with_capacity(rings * segments);
    for i in 0..rings {
        for j in 0..segments {
            positions.push(point(i, TAU * j as f64 / segments as f64));
        }
    }
    let idx = |i: usize, j: usize| ((i % rings) * segments + j % segments) as u32;
    let mut triangles = Vec::with_capacity(rings * segments * 2);
    for i in 0..rings {
        for j in 0..segments {
            let (a, b, c, d) = (idx(i, j), idx(i, j + 1), idx(i + 1, j + 1), idx(i + 1, j));
            triangles.push([a, b, c]);
            triangles.push([a, c, d]);
        }
    }
    TriMesh::new(positions, triangles)
}

/// The point at radius `r`, height `y`, angle `a` (0 at +z, as `mesh::shapes::revolve`).
fn at(r: f64, y: f64, a: f64) -> [f64; 3] {
    [r * a.sin(), y, r * a.cos()]
}

/// A closed ring (thick-walled tube): outer radius `r_outer`, wall `wall`, height `height`, base
/// at y = 0, axis +y.
pub fn closed_ring(r_outer: f64, wall: f64, height: f64, segments: usize) -> TriMesh {
    let ri = r_outer - wall;
    let profile = [(r_outer, 0.0), (r_outer, height), (ri, height), (ri, 0.0)];
    ring_loop(4, segments, |i, a| at(profile[i].0, profile[i].1, a))
}

/// A lithophane-like lampshade shell: an inner wall bulging from 45 to 53 mm radius over `height`,
/// an outer wall 1.0–2.4 mm outside it with a photo-like thickness pattern, and flat rim caps.
///
/// Faces: `4 * rows * segments + 4 * segments`.
pub fn lampshade_shell(height: f64, rows: usize, segments: usize) -> TriMesh {
    let inner = |y: f64| 45.0 + 8.0 * (PI * y / height).sin();
    // Smooth "photo" content plus fine texture, mapped to 1.0..=2.4 mm.
    let thickness = |y: f64, a: f64| {
        let v = y / height;
        let s = 0.45 * (3.0 * a + 5.0 * v).sin() * (7.0 * v).cos()
            + 0.30 * (11.0 * a - 17.0 * v).sin()
            + 0.15 * (41.0 * a + 29.0 * v).cos()
            + 0.10 * (97.0 * a).sin() * (83.0 * v).sin();
        1.7 + 0.7 * s.clamp(-1.0, 1.0)
    };
    // Rings 0..=rows go up the outside, rows+1..=2*rows+1 come down the inside.
    let rings = 2 * (rows + 1);
    ring_loop(rings, segments, |i, a| {
        if i <= rows {
            let y = height * i as f64 / rows as f64;
            at(inner(y) + thickness(y, a), y, a)
        } else {
            let y = height * (rings - 1 - i) as f64 / rows as f64;
            at(inner(y), y, a)
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ring_volume_is_the_annulus_times_height() {
        let m = closed_ring(50.0, 2.0, 3.0, 2048);
        let exact = PI * (50.0f64.powi(2) - 48.0f64.powi(2)) * 3.0;
        assert!((m.signed_volume() - exact).abs() / exact < 1e-5, "{}", m.signed_volume());
    }

    #[test]
    fn shell_is_outward_and_has_the_stated_faces() {
        let m = lampshade_shell(150.0, 20, 64);
        assert_eq!(m.face_count(), 4 * 20 * 64 + 4 * 64);
        assert!(m.signed_volume() > 0.0);
    }
}
