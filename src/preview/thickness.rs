//! Measuring the wall of a finished mesh: how thick it really is where light goes through.

use super::grid::FaceGrid;
use crate::mesh::vector::{cross, dot, sub};
use crate::mesh::TriMesh;
use rayon::prelude::*;

/// Why the wall could not be measured at a point.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Unmeasured {
    /// The point does not lie on the mesh's wall (a foreign mesh, or a different surface).
    NotOnMesh,
    /// No outer wall within reach along the normal (a hole, or an open mesh).
    NoOuterWall,
}

/// Casts rays through the wall of a closed mesh.
pub struct WallProbe<'a> {
    grid: FaceGrid<'a>,
    /// The ray starts this far before the point, so the wall the point lies on is crossed first.
    back_off_mm: f64,
    /// How far from the point that first crossing may be and still count as "on the wall".
    on_wall_tol_mm: f64,
    /// Walls thicker than this are reported as missing (the ray left through something else).
    max_mm: f64,
}

impl<'a> WallProbe<'a> {
    /// Index `mesh` (the final closed solid); walls thicker than `max_mm` count as not measured.
    pub fn new(mesh: &'a TriMesh, max_mm: f64) -> Self {
        Self { grid: FaceGrid::new(mesh), back_off_mm: 0.1, on_wall_tol_mm: 0.05, max_mm }
    }

    /// Wall thickness at `p`, a point on the solid's boundary, measured along `into` (unit, pointing
    /// into the material): the distance from where the ray enters at `p` to where it next leaves.
    pub fn thickness(&self, p: [f64; 3], into: [f64; 3]) -> Result<f64, Unmeasured> {
        let b = self.back_off_mm;
        let o = [p[0] - b * into[0], p[1] - b * into[1], p[2] - b * into[2]];
        let reach = b + self.max_mm;
        // The ray enters the wall the point lies on within the tolerance of `b` (where faces meet at
        // the point, e.g. a rim, the entering one counts), and leaves it beyond.
        let (entry, out) = self.grid.entry_and_exit(o, into, 0.0, b + self.on_wall_tol_mm, reach);
        let first = entry.filter(|e| (e.t - b).abs() <= self.on_wall_tol_mm).ok_or(Unmeasured::NotOnMesh)?;
        let out = out.ok_or(Unmeasured::NoOuterWall)?;
        Ok(out.t - first.t)
    }
}

/// Unit vertex normals, angle-weighted from the faces, shared by vertices at the same point (zero
/// vector for an isolated vertex).
pub(crate) fn vertex_normals(mesh: &TriMesh) -> Vec<[f64; 3]> {
    let mut n = vec![[0.0f64; 3]; mesh.vertex_count()];
    for (f, t) in mesh.triangles.iter().enumerate() {
        let c = mesh.corners(f);
        let fa = cross(sub(c[1], c[0]), sub(c[2], c[0]));
        let l = dot(fa, fa).sqrt();
        if l == 0.0 {
            continue;
        }
        for k in 0..3 {
            // Weighted by the corner angle, so a vertex's normal does not lean towards the side
            // where a regular grid happens to put more (thinner) triangles, e.g. along a rim.
            let u = sub(c[(k + 1) % 3], c[k]);
            let v = sub(c[(k + 2) % 3], c[k]);
            let cosang = dot(u, v) / (dot(u, u) * dot(v, v)).sqrt();
            let w = cosang.clamp(-1.0, 1.0).acos() / l;
            let e = &mut n[t[k] as usize];
            for j in 0..3 {
                e[j] += w * fa[j];
            }
        }
    }
    // Copies of one point (a surface cut open at its seam) share one normal, from both sides:
    // sort by position, then sum each run of equal positions.
    let mut idx: Vec<u32> = (0..mesh.vertex_count() as u32).collect();
    let key = |v: u32| mesh.positions[v as usize].map(f64::to_bits);
    idx.par_sort_unstable_by_key(|&v| (key(v), v));
    let mut i = 0;
    while i < idx.len() {
        let mut j = i + 1;
        while j < idx.len() && key(idx[j]) == key(idx[i]) {
            j += 1;
        }
        if j - i > 1 {
            let mut sum = [0.0; 3];
            for &v in &idx[i..j] {
                for k in 0..3 {
                    sum[k] += n[v as usize][k];
                }
            }
            for &v in &idx[i..j] {
                n[v as usize] = sum;
            }
        }
        i = j;
    }
    for e in &mut n {
        let l = dot(*e, *e).sqrt();
        if l > 0.0 {
            *e = [e[0] / l, e[1] / l, e[2] / l];
        }
    }
    n
}

/// Measured thickness at each vertex of a surface, with what could not be measured.
#[derive(Clone, Debug, PartialEq)]
pub struct ThicknessMap {
    /// Per vertex: thickness in mm, or why it is missing.
    pub per_vertex: Vec<Result<f64, Unmeasured>>,
}

impl ThicknessMap {
    /// Number of vertices not measured for each reason: (not on the mesh, no outer wall).
    pub fn unmeasured_counts(&self) -> (usize, usize) {
        let off = self.per_vertex.iter().filter(|r| **r == Err(Unmeasured::NotOnMesh)).count();
        let hole = self.per_vertex.iter().filter(|r| **r == Err(Unmeasured::NoOuterWall)).count();
        (off, hole)
    }

    /// Smallest and largest measured thickness, `None` if nothing was measured.
    pub fn range(&self) -> Option<(f64, f64)> {
        let mut it = self.per_vertex.iter().filter_map(|r| r.ok());
        let first = it.next()?;
        Some(it.fold((first, first), |(lo, hi), v| (lo.min(v), hi.max(v))))
    }
}

/// For each vertex of `inner` (the lampshade's inner surface, normals pointing out of the shade), the
/// distance along its normal to the outer wall of the final mesh `probe` was built on.
pub fn measure_inner(probe: &WallProbe, inner: &TriMesh) -> ThicknessMap {
    let normals = vertex_normals(inner);
    let per_vertex = inner
        .positions
        .par_iter()
        .zip(normals.par_iter())
        .map(|(&p, &n)| if dot(n, n) == 0.0 { Err(Unmeasured::NotOnMesh) } else { probe.thickness(p, n) })
        .collect();
    ThicknessMap { per_vertex }
}

/// For each vertex of the closed solid itself, the wall thickness straight in from that vertex (along
/// the inward normal): what colours the 3-D renders, on the outer and the inner wall alike.
pub fn measure_solid(probe: &WallProbe, mesh: &TriMesh) -> ThicknessMap {
    let normals = vertex_normals(mesh);
    let per_vertex = mesh
        .positions
        .par_iter()
        .zip(normals.par_iter())
        .map(|(&p, &n)| {
            if dot(n, n) == 0.0 {
                Err(Unmeasured::NotOnMesh)
            } else {
                probe.thickness(p, [-n[0], -n[1], -n[2]])
            }
        })
        .collect();
    ThicknessMap { per_vertex }
}
