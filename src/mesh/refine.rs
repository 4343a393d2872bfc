//! Refinement that stays on the input surface until edges reach a target spacing.
//!
//! Every edge longer than the spacing is cut into `ceil(len / spacing)` equal segments, the same
//! for both faces that share it, so the result has no T-junctions. Each face is then filled with
//! rows ("rungs") running from its two long sides towards its shortest side, consecutive rungs
//! zipped into triangles along the shorter diagonal. A long CAD sliver (3 mm × 120 mm) becomes a
//! strip of near-equilateral triangles instead of a fan of needles, which longest-edge bisection
//! produces (measured: 7× the triangles on a 200-sliver cylinder). All new points lie on the
//! input faces, so the surface, its boundary loops and its face orientation are unchanged, and an
//! edge no longer than the spacing is never split. Cost is linear in the output size.

use super::TriMesh;
use rayon::prelude::*;

/// Why a mesh could not be refined.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RefineError {
    /// The spacing is not a positive finite length.
    #[error("refinement spacing must be a positive length in mm, got {0}")]
    BadSpacing(f64),
    /// The refined mesh would have more triangles than allowed.
    #[error(
        "refining to {spacing_mm} mm spacing needs at least {needed} triangles, more than the limit of \
         {limit}; use a coarser spacing or raise the limit"
    )]
    TooManyTriangles {
        /// The requested spacing.
        spacing_mm: f64,
        /// Triangles the refinement needs (a lower bound when refused up front).
        needed: u64,
        /// The limit.
        limit: usize,
    },
}

/// Split edges longer than `spacing_mm` and fill faces to match, staying on the input surface.
///
/// Boundary loops and face orientation are preserved, and the result has no T-junctions.
/// Refuses, before allocating the result, when it would exceed `max_triangles`.
pub fn refine_to_spacing(
    mesh: &TriMesh,
    spacing_mm: f64,
    max_triangles: usize,
) -> Result<TriMesh, RefineError> {
    if !(spacing_mm.is_finite() && spacing_mm > 0.0) {
        return Err(RefineError::BadSpacing(spacing_mm));
    }
    // The common case for a fine export: no edge longer than the spacing, nothing to cut; one pass
    // over the faces instead of building the edge table.
    let s2 = spacing_mm * spacing_mm;
    let fine = mesh.triangles.par_iter().all(|t| {
        let c = t.map(|i| mesh.positions[i as usize]);
        (0..3).all(|k| {
            let (p, q) = (c[k], c[(k + 1) % 3]);
            (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2) <= s2
        })
    });
    if fine {
        return Ok(mesh.clone());
    }
    let needed = min_triangles_for_spacing(mesh, spacing_mm);
    if needed > max_triangles as u64 {
        return Err(RefineError::TooManyTriangles { spacing_mm, needed, limit: max_triangles });
    }
    let too_many = |needed: u64| RefineError::TooManyTriangles { spacing_mm, needed, limit: max_triangles };
    let edges = EdgeTable::new(&mesh.triangles, &mesh.positions);
    // Segments per edge; checked against the limit before anything big is allocated.
    let mut segments = Vec::with_capacity(edges.len2.len());
    let mut edge_points: u64 = 0;
    for &l2 in &edges.len2 {
        let n = (l2.sqrt() / spacing_mm).ceil().max(1.0);
        if n > max_triangles as f64 {
            return Err(too_many(n as u64));
        }
        segments.push(n as u32);
        edge_points += n as u64 - 1;
    }
    let pos = &mesh.positions;
    let rung_segments = |(p, q): ([f64; 3], [f64; 3])| -> u32 {
        let d = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt();
        (d / spacing_mm).ceil().max(1.0) as u32
    };
    // Count pass: exact output size per face.
    let mut total_triangles: u64 = 0;
    let mut total_points: u64 = mesh.positions.len() as u64 + edge_points;
    for t in 0..mesh.face_count() {
        let f = FaceLayout::new(mesh, &edges, &segments, t);
        let mut prev_m = 0u32;
        let mut prev = (0u32, 0u32);
        for k in 1..=f.rows {
            let (l, r) = f.ends(k);
            let m = if k == f.rows { f.n_bc } else { rung_segments(f.end_positions(pos, l, r)) };
            if k < f.rows {
                total_points += m as u64 - 1;
            }
            // A strip between rungs with m and prev_m segments has m + prev_m triangles, less one
            // for each side where the two rungs share their end point.
            total_triangles += (m + prev_m) as u64 - (l == prev.0) as u64 - (r == prev.1) as u64;
            prev_m = m;
            prev = (l, r);
        }
        if total_triangles > max_triangles as u64 {
            return Err(too_many(total_triangles));
        }
    }
    if total_points > u32::MAX as u64 {
        return Err(too_many(total_triangles));
    }
    let mut positions = Vec::with_capacity(total_points as usize);
    positions.extend_from_slice(&mesh.positions);
    // Interior points of edge e, from ends[e][0] towards ends[e][1], start at edge_base[e].
    let mut edge_base = Vec::with_capacity(segments.len());
    for (e, &n) in segments.iter().enumerate() {
        edge_base.push(positions.len() as u32);
        let [a, b] = edges.ends[e];
        let (p, q) = (pos[a as usize], pos[b as usize]);
        for i in 1..n {
            let s = i as f64 / n as f64;
            positions.push(lerp(p, q, s));
        }
    }
    let mut triangles = Vec::with_capacity(total_triangles as usize);
    let (mut rung_p, mut rung_q): (Vec<u32>, Vec<u32>) = (Vec::new(), Vec::new());
    for t in 0..mesh.face_count() {
        let f = FaceLayout::new(mesh, &edges, &segments, t);
        rung_p.clear();
        rung_p.push(f.apex);
        for k in 1..=f.rows {
            rung_q.clear();
            if k == f.rows {
                for i in 0..=f.n_bc {
                    rung_q.push(edge_point(&edges, &segments, &edge_base, f.e_bc, f.b, i));
                }
            } else {
                let (l, r) = f.ends(k);
                let (a, b) = (
                    f.left_point_id(&edges, &segments, &edge_base, l),
                    f.right_point_id(&edges, &segments, &edge_base, r),
                );
                let m = rung_segments(f.end_positions(pos, l, r));
                let (p, q) = (positions[a as usize], positions[b as usize]);
                rung_q.push(a);
                for i in 1..m {
                    rung_q.push(positions.len() as u32);
                    positions.push(lerp(p, q, i as f64 / m as f64));
                }
                rung_q.push(b);
            }
            zip_rungs(&positions, &rung_p, &rung_q, &mut triangles);
            std::mem::swap(&mut rung_p, &mut rung_q);
        }
    }
    debug_assert_eq!(triangles.len() as u64, total_triangles);
    Ok(TriMesh::new(positions, triangles))
}

fn lerp(p: [f64; 3], q: [f64; 3], s: f64) -> [f64; 3] {
    [p[0] + (q[0] - p[0]) * s, p[1] + (q[1] - p[1]) * s, p[2] + (q[2] - p[2]) * s]
}

/// Point `i` of `segments[e]` along edge `e` counted from its end `from`.
fn edge_point(edges: &EdgeTable, segments: &[u32], edge_base: &[u32], e: u32, from: u32, i: u32) -> u32 {
    let n = segments[e as usize];
    let [a, b] = edges.ends[e as usize];
    let (start, end) = if from == a { (a, b) } else { (b, a) };
    if i == 0 {
        start
    } else if i == n {
        end
    } else if from == a {
        edge_base[e as usize] + i - 1
    } else {
        edge_base[e as usize] + (n - i) - 1
    }
}

/// How one face is filled: apex A opposite its shortest side BC (A, B, C in the face's order),
/// `rows` rungs from A to BC, rung k ending on AB and AC at points `ends(k)`.
struct FaceLayout {
    apex: u32,
    b: u32,
    c: u32,
    e_ab: u32,
    e_ac: u32,
    e_bc: u32,
    n_ab: u32,
    n_ac: u32,
    n_bc: u32,
    rows: u32,
}

impl FaceLayout {
    fn new(mesh: &TriMesh, edges: &EdgeTable, segments: &[u32], t: usize) -> Self {
        let v = mesh.triangles[t];
        let e = edges.of_triangle(t);
        // Edge k joins corner k and k + 1; the apex is the corner opposite the shortest edge.
        let mut ks = 0;
        for k in 1..3 {
            if edges.len2[e[k] as usize] < edges.len2[e[ks] as usize] {
                ks = k;
            }
        }
        let a = (ks + 2) % 3;
        let (e_ab, e_bc, e_ac) = (e[a], e[(a + 1) % 3], e[(a + 2) % 3]);
        let (n_ab, n_ac, n_bc) = (segments[e_ab as usize], segments[e_ac as usize], segments[e_bc as usize]);
        Self {
            apex: v[a],
            b: v[(a + 1) % 3],
            c: v[(a + 2) % 3],
            e_ab,
            e_ac,
            e_bc,
            n_ab,
            n_ac,
            n_bc,
            rows: n_ab.max(n_ac),
        }
    }

    /// Indices along AB and AC (from A) where rung k ends; each steps by 0 or 1 per rung.
    fn ends(&self, k: u32) -> (u32, u32) {
        let rows = self.rows as u64;
        (((k as u64 * self.n_ab as u64) / rows) as u32, ((k as u64 * self.n_ac as u64) / rows) as u32)
    }

    /// Positions of rung ends at AB index `l` and AC index `r`, both measured from the apex.
    fn end_positions(&self, pos: &[[f64; 3]], l: u32, r: u32) -> ([f64; 3], [f64; 3]) {
        let a = pos[self.apex as usize];
        (
            lerp(a, pos[self.b as usize], l as f64 / self.n_ab as f64),
            lerp(a, pos[self.c as usize], r as f64 / self.n_ac as f64),
        )
    }

    fn left_point_id(&self, edges: &EdgeTable, segments: &[u32], base: &[u32], i: u32) -> u32 {
        edge_point(edges, segments, base, self.e_ab, self.apex, i)
    }

    fn right_point_id(&self, edges: &EdgeTable, segments: &[u32], base: &[u32], i: u32) -> u32 {
        edge_point(edges, segments, base, self.e_ac, self.apex, i)
    }
}

/// Triangulate the strip between rung `p` (nearer the apex) and rung `q`, both running from the
/// AB side to the AC side, along the shorter diagonal; faces keep the parent's orientation.
fn zip_rungs(pos: &[[f64; 3]], p: &[u32], q: &[u32], out: &mut Vec<[u32; 3]>) {
    let d2 = |a: u32, b: u32| {
        let (x, y) = (pos[a as usize], pos[b as usize]);
        (x[0] - y[0]).powi(2) + (x[1] - y[1]).powi(2) + (x[2] - y[2]).powi(2)
    };
    let (mut i, mut j) = (0, 0);
    let (ni, nj) = (p.len() - 1, q.len() - 1);
    while i < ni || j < nj {
        let advance_q = if i == ni {
            true
        } else if j == nj {
            false
        } else {
            d2(p[i], q[j + 1]) <= d2(p[i + 1], q[j])
        };
        let tri = if advance_q {
            j += 1;
            [p[i], q[j - 1], q[j]]
        } else {
            i += 1;
            [p[i - 1], q[j], p[i]]
        };
        // Rungs sharing an end point on a side give one empty triangle there: skip it.
        if tri[0] != tri[1] && tri[1] != tri[2] && tri[0] != tri[2] {
            out.push(tri);
        }
    }
}

/// A lower bound on the triangles needed: every final triangle has edges ≤ `spacing`, hence area
/// ≤ √3/4 · spacing², and no triangle disappears.
pub(crate) fn min_triangles_for_spacing(mesh: &TriMesh, spacing_mm: f64) -> u64 {
    let cap = 3f64.sqrt() / 4.0 * spacing_mm * spacing_mm;
    (0..mesh.face_count())
        .map(|f| {
            let [a, b, c] = mesh.corners(f);
            let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
            let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
            let area = 0.5 * (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            (area / cap).ceil().max(1.0) as u64
        })
        .sum()
}

/// Edges of a triangle list: ids per triangle side, endpoints and squared lengths, built by
/// sorting (no hashing).
struct EdgeTable {
    /// `of_tri[3 t + k]`: edge joining corner k and k+1 of triangle t.
    of_tri: Vec<u32>,
    /// Endpoints (smaller index first).
    ends: Vec<[u32; 2]>,
    /// Squared length, computed from the sorted endpoints so both sides agree bit for bit.
    len2: Vec<f64>,
}

impl EdgeTable {
    fn new(triangles: &[[u32; 3]], positions: &[[f64; 3]]) -> Self {
        let mut sides: Vec<(u64, u32)> = Vec::with_capacity(triangles.len() * 3);
        for (t, tri) in triangles.iter().enumerate() {
            for k in 0..3 {
                let (a, b) = (tri[k], tri[(k + 1) % 3]);
                let key = ((a.min(b) as u64) << 32) | a.max(b) as u64;
                sides.push((key, (3 * t + k) as u32));
            }
        }
        sides.sort_unstable();
        let mut of_tri = vec![0u32; sides.len()];
        let mut ends = Vec::with_capacity(sides.len() / 2 + 1);
        let mut len2 = Vec::with_capacity(sides.len() / 2 + 1);
        let mut i = 0;
        while i < sides.len() {
            let key = sides[i].0;
            let e = ends.len() as u32;
            let (a, b) = ((key >> 32) as u32, key as u32);
            let (p, q) = (positions[a as usize], positions[b as usize]);
            ends.push([a, b]);
            len2.push((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2));
            while i < sides.len() && sides[i].0 == key {
                of_tri[sides[i].1 as usize] = e;
                i += 1;
            }
        }
        Self { of_tri, ends, len2 }
    }

    fn of_triangle(&self, t: usize) -> [u32; 3] {
        [self.of_tri[3 * t], self.of_tri[3 * t + 1], self.of_tri[3 * t + 2]]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::shapes;

    fn area(m: &TriMesh) -> f64 {
        (0..m.face_count())
            .map(|f| {
                let [a, b, c] = m.corners(f);
                let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
                let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
                let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
                0.5 * (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt()
            })
            .sum()
    }

    fn edge_lengths(m: &TriMesh) -> Vec<f64> {
        let t = EdgeTable::new(&m.triangles, &m.positions);
        t.len2.iter().map(|l| l.sqrt()).collect()
    }

    /// Edge (a, b) → number of faces using it in each direction: (forward, backward).
    fn directed_counts(m: &TriMesh) -> std::collections::HashMap<[u32; 2], (u32, u32)> {
        let mut map = std::collections::HashMap::new();
        for t in &m.triangles {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                let e = map.entry([a.min(b), a.max(b)]).or_insert((0, 0));
                if a < b {
                    e.0 += 1
                } else {
                    e.1 += 1
                }
            }
        }
        map
    }

    /// Boundary edges (used once): count, total length, longest.
    fn boundary(m: &TriMesh) -> (usize, f64, f64) {
        let d = directed_counts(m);
        let mut n = 0;
        let mut len = 0.0;
        let mut longest = 0.0f64;
        for (e, (f, b)) in &d {
            if f + b == 1 {
                n += 1;
                let (p, q) = (m.positions[e[0] as usize], m.positions[e[1] as usize]);
                let l = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt();
                len += l;
                longest = longest.max(l);
            }
        }
        (n, len, longest)
    }

    fn min_angle_deg(m: &TriMesh) -> f64 {
        let mut worst = 180.0f64;
        for f in 0..m.face_count() {
            let c = m.corners(f);
            for k in 0..3 {
                let (a, b, o) = (c[(k + 1) % 3], c[(k + 2) % 3], c[k]);
                let u = [a[0] - o[0], a[1] - o[1], a[2] - o[2]];
                let v = [b[0] - o[0], b[1] - o[1], b[2] - o[2]];
                let dot = u[0] * v[0] + u[1] * v[1] + u[2] * v[2];
                let nu = (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]).sqrt();
                let nv = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                worst = worst.min((dot / (nu * nv)).clamp(-1.0, 1.0).acos().to_degrees());
            }
        }
        worst
    }

    #[test]
    fn cad_sliver_cylinder_becomes_well_spaced_and_conforming() {
        // 100 columns × 1 row: 200 slivers 3.1 mm wide and 120 mm tall.
        let m = shapes::cylinder(50.0, 120.0, 100, 1);
        assert_eq!(m.face_count(), 200);
        let s = 2.0;
        let r = refine_to_spacing(&m, s, 1_000_000).unwrap();
        let lens = edge_lengths(&r);
        let max = lens.iter().cloned().fold(0.0, f64::max);
        let over = lens.iter().filter(|&&l| l > s).count();
        let mean = lens.iter().sum::<f64>() / lens.len() as f64;
        let min_angle = min_angle_deg(&r);
        eprintln!(
            "max {max}, {over}/{} edges over s, mean {mean}, {} faces, min angle {min_angle}°",
            lens.len(),
            r.face_count()
        );
        // Rows and points along rows are at most `s` apart, so only cell diagonals exceed it.
        assert!(max <= s * std::f64::consts::SQRT_2 + 1e-9, "longest edge {max}");
        // Not finer than asked: the mean edge stays near the spacing.
        assert!(mean > 0.6 * s, "mean edge {mean}");
        // No angle worse than the input's own sliver angle (its apex is kept).
        assert!(min_angle >= min_angle_deg(&m) - 1e-9, "{min_angle}° < {}°", min_angle_deg(&m));
        // Interior edges in exactly two faces with opposite directions: no T-junction, same orientation.
        for (e, (f, b)) in directed_counts(&r) {
            assert!((f, b) == (1, 1) || f + b == 1, "edge {e:?}: {f} forward, {b} backward");
        }
        // Same surface: area and boundary length unchanged, boundary only subdivided.
        assert!((area(&r) - area(&m)).abs() < 1e-9 * area(&m));
        let (nb0, lb0, _) = boundary(&m);
        let (nb1, lb1, longest) = boundary(&r);
        assert!(nb1 > nb0);
        // Input edges (here the rims) are cut into pieces no longer than the spacing.
        assert!(longest <= s + 1e-12, "boundary edge {longest}");
        assert!((lb1 - lb0).abs() < 1e-9 * lb0);
        // Every new vertex lies on the cylinder's facets: radius between the chord's and r.
        let chord = 50.0 * (std::f64::consts::PI / 100.0).cos();
        for p in &r.positions {
            let rad = (p[0] * p[0] + p[2] * p[2]).sqrt();
            assert!(rad <= 50.0 + 1e-9 && rad >= chord - 1e-9, "{p:?}");
            assert!(p[1] >= -1e-12 && p[1] <= 120.0 + 1e-12);
        }
        // Near the ideal count for equilateral-ish 2 mm triangles on 2πr × h ≈ 37700 mm².
        let ideal = min_triangles_for_spacing(&m, s) as f64;
        assert!((r.face_count() as f64) < 4.0 * ideal, "{} triangles vs bound {ideal}", r.face_count());
    }

    #[test]
    fn big_equilateral_triangle_becomes_the_regular_grid() {
        let h = 100.0 * 3f64.sqrt() / 2.0;
        let m = TriMesh::new(vec![[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [50.0, h, 0.0]], vec![[0, 1, 2]]);
        let r = refine_to_spacing(&m, 1.0, 1_000_000).unwrap();
        // 100 segments per side: the level-100 barycentric grid, 100² faces, (101·102)/2 vertices.
        assert_eq!(r.face_count(), 10_000);
        assert_eq!(r.vertex_count(), 101 * 102 / 2);
        assert!((area(&r) - area(&m)).abs() < 1e-9 * area(&m));
        let max = edge_lengths(&r).into_iter().fold(0.0, f64::max);
        assert!(max <= 1.0 + 1e-9, "{max}");
        for t in &r.triangles {
            let [a, b, c] = t.map(|v| r.positions[v as usize]);
            assert!((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]) > 0.0, "flipped face");
        }
    }

    #[test]
    fn orientation_kept_per_face() {
        let m = shapes::cone(30.0, 15.0, 40.0, 12, 2);
        let r = refine_to_spacing(&m, 3.0, 1_000_000).unwrap();
        // Every face still points away from the axis, like the input's.
        for f in 0..r.face_count() {
            let [a, b, c] = r.corners(f);
            let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
            let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
            let centre = [(a[0] + b[0] + c[0]) / 3.0, (a[2] + b[2] + c[2]) / 3.0];
            assert!(n[0] * centre[0] + n[2] * centre[1] > 0.0, "face {f} flipped");
        }
    }

    #[test]
    fn already_fine_mesh_is_unchanged() {
        let m = shapes::cylinder(10.0, 10.0, 64, 20);
        let r = refine_to_spacing(&m, 5.0, 1_000_000).unwrap();
        assert_eq!(r.positions, m.positions);
        assert_eq!(r.face_count(), m.face_count());
        for (a, b) in r.triangles.iter().zip(&m.triangles) {
            let rotations = [*b, [b[1], b[2], b[0]], [b[2], b[0], b[1]]];
            assert!(rotations.contains(a), "{a:?} is not {b:?} rotated");
        }
    }

    #[test]
    fn refuses_before_allocating_when_too_fine() {
        // 300 × 150 mm shade at 0.05 mm would be tens of millions of triangles.
        let m = shapes::cylinder(47.7, 150.0, 64, 1);
        let e = refine_to_spacing(&m, 0.05, 4_000_000).unwrap_err();
        assert!(matches!(e, RefineError::TooManyTriangles { needed, .. } if needed > 4_000_000), "{e}");
        assert!(matches!(refine_to_spacing(&m, 0.0, 10), Err(RefineError::BadSpacing(_))));
        assert!(matches!(refine_to_spacing(&m, f64::NAN, 10), Err(RefineError::BadSpacing(_))));
        // Just past what the pass-by-pass count allows is refused too, not truncated.
        let ok = refine_to_spacing(&m, 5.0, 1_000_000).unwrap();
        let e = refine_to_spacing(&m, 5.0, ok.face_count() - 1).unwrap_err();
        assert!(matches!(e, RefineError::TooManyTriangles { .. }));
    }
}
