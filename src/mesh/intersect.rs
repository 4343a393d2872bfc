//! Self-intersection test: a uniform-grid broad phase and an orientation-predicate triangle test.
//!
//! Faces that share a vertex are never tested against each other (neighbours touch by construction).

use super::TriMesh;
use rayon::prelude::*;

type P = [f64; 3];

use super::vector::{cross, dot, sub};

fn orient2d(a: [f64; 2], b: [f64; 2], c: [f64; 2]) -> f64 {
    (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
}

fn segments_cross_2d(p: [f64; 2], q: [f64; 2], a: [f64; 2], b: [f64; 2]) -> bool {
    let d1 = orient2d(p, q, a);
    let d2 = orient2d(p, q, b);
    let d3 = orient2d(a, b, p);
    let d4 = orient2d(a, b, q);
    ((d1 > 0.0) != (d2 > 0.0) || d1 == 0.0 || d2 == 0.0)
        && ((d3 > 0.0) != (d4 > 0.0) || d3 == 0.0 || d4 == 0.0)
        && !(d1 == 0.0 && d2 == 0.0 && d3 == 0.0 && d4 == 0.0 && !collinear_overlap(p, q, a, b))
}

fn collinear_overlap(p: [f64; 2], q: [f64; 2], a: [f64; 2], b: [f64; 2]) -> bool {
    (0..2).all(|k| p[k].min(q[k]) <= a[k].max(b[k]) && a[k].min(b[k]) <= p[k].max(q[k]))
}

fn inside_2d(p: [f64; 2], t: &[[f64; 2]; 3]) -> bool {
    let d = [orient2d(t[0], t[1], p), orient2d(t[1], t[2], p), orient2d(t[2], t[0], p)];
    d.iter().all(|&x| x >= 0.0) || d.iter().all(|&x| x <= 0.0)
}

fn coplanar_overlap(t: &[P; 3], u: &[P; 3]) -> bool {
    let n = cross(sub(t[1], t[0]), sub(t[2], t[0]));
    let k = (0..3).max_by(|&i, &j| n[i].abs().total_cmp(&n[j].abs())).unwrap_or(2);
    let (i, j) = ((k + 1) % 3, (k + 2) % 3);
    let a: [[f64; 2]; 3] = [[t[0][i], t[0][j]], [t[1][i], t[1][j]], [t[2][i], t[2][j]]];
    let b: [[f64; 2]; 3] = [[u[0][i], u[0][j]], [u[1][i], u[1][j]], [u[2][i], u[2][j]]];
    for x in 0..3 {
        for y in 0..3 {
            if segments_cross_2d(a[x], a[(x + 1) % 3], b[y], b[(y + 1) % 3]) {
                return true;
            }
        }
    }
    inside_2d(a[0], &b) || inside_2d(b[0], &a)
}

/// Signed distances of `u`'s corners to the plane of `t`, snapped to 0 within `tol`.
fn plane_distances(t: &[P; 3], u: &[P; 3], tol: f64) -> Option<[f64; 3]> {
    let n = cross(sub(t[1], t[0]), sub(t[2], t[0]));
    let l = dot(n, n).sqrt();
    if l.is_nan() || l <= 0.0 {
        return None;
    }
    Some(u.map(|p| {
        let d = dot(n, sub(p, t[0])) / l;
        if d.abs() <= tol {
            0.0
        } else {
            d
        }
    }))
}

/// Where a triangle crossing a plane meets it, as an interval of projections `p` on the common line
/// (Möller 1997); `d` are its corners' plane distances with both signs present.
fn crossing_interval(p: [f64; 3], d: [f64; 3]) -> (f64, f64) {
    let alone = if d[0] * d[1] > 0.0 {
        2
    } else if d[0] * d[2] > 0.0 {
        1
    } else if d[1] * d[2] > 0.0 || d[0] != 0.0 {
        0
    } else if d[1] != 0.0 {
        1
    } else {
        2
    };
    let (b, c) = ((alone + 1) % 3, (alone + 2) % 3);
    let at = |o: usize| p[alone] + (p[o] - p[alone]) * d[alone] / (d[alone] - d[o]);
    let (x, y) = (at(b), at(c));
    (x.min(y), x.max(y))
}

/// Whether triangles `t` and `u` overlap. Contact within a relative tolerance (touching at a vertex or
/// edge) does not count; coplanar triangles are tested in 2-D.
pub(crate) fn triangles_intersect(t: &[P; 3], u: &[P; 3]) -> bool {
    let scale = t.iter().chain(u).flat_map(|p| p.iter()).fold(0.0f64, |m, c| m.max(c.abs())).max(1e-300);
    let tol = 1e-10 * scale;
    let (Some(du), Some(dt)) = (plane_distances(t, u, tol), plane_distances(u, t, tol)) else {
        return false;
    };
    let both = |d: &[f64; 3]| d.iter().any(|&x| x > 0.0) && d.iter().any(|&x| x < 0.0);
    if du.iter().all(|&d| d == 0.0) {
        return coplanar_overlap(t, u);
    }
    if !both(&du) || !both(&dt) {
        return false;
    }
    let dir = cross(cross(sub(t[1], t[0]), sub(t[2], t[0])), cross(sub(u[1], u[0]), sub(u[2], u[0])));
    let (i1, i2) =
        (crossing_interval(t.map(|p| dot(dir, p)), dt), crossing_interval(u.map(|p| dot(dir, p)), du));
    let len = dot(dir, dir).sqrt();
    i1.0.max(i2.0) < i1.1.min(i2.1) - tol * len
}

/// Up to `limit` pairs of faces (not sharing a vertex) that intersect each other, ascending.
pub fn self_intersections(mesh: &TriMesh, limit: usize) -> Vec<[u32; 2]> {
    let nf = mesh.triangles.len();
    if nf < 2 || limit == 0 {
        return Vec::new();
    }
    let boxes: Vec<(P, P)> = (0..nf).into_par_iter().map(|f| mesh.face_bounds(f)).collect();
    let Some((glo, ghi)) = mesh.bounds() else { return Vec::new() };
    let mean_extent =
        boxes.iter().map(|(lo, hi)| (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max)).sum::<f64>()
            / nf as f64;
    // Packed sort keys: cell (12 bits per axis) above the face index (28 bits), so one u64 sort groups
    // faces by cell. Cells are about twice a typical face, coarser if the box needs more than 4095.
    const AXIS_BITS: u32 = 12;
    const FACE_BITS: u32 = 64 - 3 * AXIS_BITS;
    if nf >= 1 << FACE_BITS {
        return self_intersections_brute(mesh, &boxes, limit);
    }
    let span = (0..3).map(|k| ghi[k] - glo[k]).fold(0.0, f64::max);
    let mut h = (2.0 * mean_extent).max(span / ((1 << AXIS_BITS) - 2) as f64);
    if !(h.is_finite() && h > 0.0) {
        h = 1.0;
    }
    let max_cell = (1u64 << AXIS_BITS) - 1;
    // Truncation is the floor of a number made non-negative: no libm call per coordinate.
    let cell = |x: f64, k: usize| (((x - glo[k]) / h).max(0.0) as u64).min(max_cell);
    let key = |i: u64, j: u64, k: u64| ((i << (2 * AXIS_BITS)) | (j << AXIS_BITS) | k) << FACE_BITS;
    let face_mask = (1u64 << FACE_BITS) - 1;
    // Faces spanning very many cells (coarse input) are tested against everything instead.
    let huge: Vec<u32> = (0..nf as u32)
        .into_par_iter()
        .filter(|&f| {
            let (lo, hi) = &boxes[f as usize];
            (0..3).map(|k| cell(hi[k], k) - cell(lo[k], k) + 1).product::<u64>() > 512
        })
        .collect();
    let mut entries: Vec<u64> = (0..nf)
        .into_par_iter()
        .flat_map_iter(|f| {
            let (lo, hi) = &boxes[f];
            let a = [cell(lo[0], 0), cell(lo[1], 1), cell(lo[2], 2)];
            let b = [cell(hi[0], 0), cell(hi[1], 1), cell(hi[2], 2)];
            let big = (0..3).map(|k| b[k] - a[k] + 1).product::<u64>() > 512;
            let (a, b) = if big { ([1, 1, 1], [0, 0, 0]) } else { (a, b) };
            (a[0]..=b[0]).flat_map(move |i| {
                (a[1]..=b[1]).flat_map(move |j| (a[2]..=b[2]).map(move |k| key(i, j, k) | f as u64))
            })
        })
        .collect();
    entries.par_sort_unstable();
    let mut groups: Vec<(usize, usize)> = Vec::new();
    let mut s = 0;
    for i in 1..=entries.len() {
        if i == entries.len() || (entries[i] & !face_mask) != (entries[s] & !face_mask) {
            if i - s > 1 {
                groups.push((s, i));
            }
            s = i;
        }
    }
    let overlap = |f: usize, g: usize| {
        let (a, b) = (&boxes[f], &boxes[g]);
        (0..3).all(|k| a.0[k] <= b.1[k] && b.0[k] <= a.1[k])
    };
    let shares_vertex = |f: usize, g: usize| {
        let (t, u) = (mesh.triangles[f], mesh.triangles[g]);
        t.iter().any(|v| u.contains(v))
    };
    let test = |f: usize, g: usize| -> bool {
        overlap(f, g) && !shares_vertex(f, g) && triangles_intersect(&mesh.corners(f), &mesh.corners(g))
    };
    let found = std::sync::atomic::AtomicUsize::new(0);
    let mut pairs: Vec<[u32; 2]> = groups
        .par_iter()
        .flat_map_iter(|&(s, e)| {
            let mut out = Vec::new();
            if found.load(std::sync::atomic::Ordering::Relaxed) >= limit {
                return out;
            }
            let this = entries[s] & !face_mask;
            // The cell's faces, boxes and corners side by side, so the all-pairs loop (and its
            // shared-corner test, which skips most pairs) reads cached memory.
            let cell_faces: Vec<(usize, (P, P), [u32; 3])> = entries[s..e]
                .iter()
                .map(|&k| {
                    let f = (k & face_mask) as usize;
                    (f, boxes[f], mesh.triangles[f])
                })
                .collect();
            for (x, &(f, bf, tf)) in cell_faces.iter().enumerate() {
                for &(g, bg, tg) in &cell_faces[x + 1..] {
                    if !(0..3).all(|k| bf.0[k] <= bg.1[k] && bg.0[k] <= bf.1[k]) {
                        continue;
                    }
                    // Neighbours (most overlapping pairs) are skipped before any float work.
                    if tf.iter().any(|v| tg.contains(v)) {
                        continue;
                    }
                    // Test a pair only in the cell holding the low corner of its boxes' overlap.
                    let lo = [0, 1, 2].map(|k| bf.0[k].max(bg.0[k]));
                    if key(cell(lo[0], 0), cell(lo[1], 1), cell(lo[2], 2)) != this {
                        continue;
                    }
                    if triangles_intersect(&mesh.corners(f), &mesh.corners(g)) {
                        out.push([f.min(g) as u32, f.max(g) as u32]);
                        found.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    }
                }
            }
            out
        })
        .collect();
    for &f in &huge {
        for g in 0..nf as u32 {
            if g != f && (huge.binary_search(&g).is_err() || g > f) && test(f as usize, g as usize) {
                pairs.push([f.min(g), f.max(g)]);
            }
        }
    }
    pairs.sort_unstable();
    pairs.dedup();
    pairs.truncate(limit);
    pairs
}

/// All pairs by brute force (only for meshes past the packed-key face limit of 268M faces).
fn self_intersections_brute(mesh: &TriMesh, boxes: &[(P, P)], limit: usize) -> Vec<[u32; 2]> {
    let nf = mesh.triangles.len();
    let mut out = Vec::new();
    for f in 0..nf {
        for g in f + 1..nf {
            let (a, b) = (&boxes[f], &boxes[g]);
            if (0..3).all(|k| a.0[k] <= b.1[k] && b.0[k] <= a.1[k])
                && !mesh.triangles[f].iter().any(|v| mesh.triangles[g].contains(v))
                && triangles_intersect(&mesh.corners(f), &mesh.corners(g))
            {
                out.push([f as u32, g as u32]);
                if out.len() >= limit {
                    return out;
                }
            }
        }
    }
    out
}

#[cfg(test)]
/// Whether any two faces not sharing a vertex intersect.
pub(crate) fn has_self_intersection(mesh: &TriMesh) -> bool {
    !self_intersections(mesh, 1).is_empty()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::shapes;

    #[test]
    fn crossing_and_separate_triangles() {
        let t = [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0]];
        let piercing = [[0.5, 0.5, -1.0], [0.5, 0.5, 1.0], [3.0, 3.0, 0.5]];
        let above = [[0.5, 0.5, 0.1], [1.5, 0.2, 0.2], [0.2, 1.5, 0.3]];
        let coplanar_overlapping = [[0.5, 0.5, 0.0], [3.0, 0.5, 0.0], [0.5, 3.0, 0.0]];
        let coplanar_apart = [[5.0, 5.0, 0.0], [6.0, 5.0, 0.0], [5.0, 6.0, 0.0]];
        assert!(triangles_intersect(&t, &piercing));
        assert!(!triangles_intersect(&t, &above));
        assert!(triangles_intersect(&t, &coplanar_overlapping));
        assert!(!triangles_intersect(&t, &coplanar_apart));
    }

    #[test]
    fn cylinder_is_clean_and_a_pushed_vertex_is_found() {
        let mut m = shapes::cylinder(10.0, 20.0, 32, 8);
        assert!(self_intersections(&m, 10).is_empty());
        // Push one vertex through the opposite wall.
        let v = 4 * 32;
        m.positions[v][2] = -15.0;
        assert!(has_self_intersection(&m));
    }

    #[test]
    fn grid_finds_the_same_pairs_as_brute_force() {
        let mut m = shapes::vase(10.0, 30.0, 24, 10);
        m.positions[5 * 24][2] = -16.0;
        m.positions[7 * 24 + 6][0] = -14.0;
        let mut brute = Vec::new();
        for f in 0..m.face_count() {
            for g in f + 1..m.face_count() {
                let (t, u) = (m.triangles[f], m.triangles[g]);
                if !t.iter().any(|v| u.contains(v)) && triangles_intersect(&m.corners(f), &m.corners(g)) {
                    brute.push([f as u32, g as u32]);
                }
            }
        }
        assert!(brute.len() > 4);
        assert_eq!(self_intersections(&m, usize::MAX), brute);
    }
}
