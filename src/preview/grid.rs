//! A uniform grid over a mesh's faces, for the short rays that measure a wall (a few mm through the
//! shell): each cell lists the faces whose box meets it, and a ray walks the cells it crosses
//! (3-D DDA, Amanatides & Woo 1987), nearer first, testing the faces there against the mesh itself.
//!
//! It holds face indices only, no copies of the triangles: about 30 MB for a 1.56M-face shell,
//! where the hierarchy it replaced took 280 MB (f64) or 150 MB (f32) and was most of
//! `lampshade slice`'s peak memory (issues 32 and 34).

use crate::mesh::TriMesh;
use rayon::prelude::*;

/// The grid never has more cells than this (4 bytes each), however dense the mesh.
const MAX_CELLS: usize = 4 << 20;

#[cfg(test)]
/// Which faces a ray query accepts, by how the ray crosses them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Crossing {
    /// Any face.
    Any,
    /// Faces whose normal points against the ray (the ray enters the solid).
    Entering,
    /// Faces whose normal points along the ray (the ray leaves the solid).
    Exiting,
}

/// Where a ray met a face.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Hit {
    /// Distance along the (unit) ray direction.
    pub t: f64,
    /// Face index in the mesh the grid was built on.
    pub face: u32,
    /// True when the face normal points along the ray (the ray leaves the solid there).
    pub exiting: bool,
}

/// Faces by grid cell, in compressed rows: cell `c`'s faces are `faces[starts[c]..starts[c + 1]]`.
pub(crate) struct FaceGrid<'a> {
    mesh: &'a TriMesh,
    lo: [f64; 3],
    cell: f64,
    dims: [usize; 3],
    starts: Vec<u32>,
    faces: Vec<u32>,
}

impl<'a> FaceGrid<'a> {
    /// Index every face of `mesh` (degenerate faces are kept; rays never hit them).
    pub fn new(mesh: &'a TriMesh) -> Self {
        let n = mesh.face_count();
        let (lo, hi) = mesh.bounds().unwrap_or(([0.0; 3], [0.0; 3]));
        let size = [0, 1, 2].map(|k| (hi[k] - lo[k]).max(1e-9));
        // Cells about twice a face across, so most faces sit in a few cells and a cell holds a few
        // faces; coarser when that would exceed MAX_CELLS.
        let mean_extent = if n == 0 {
            1.0
        } else {
            (0..n)
                .into_par_iter()
                .map(|f| {
                    let (a, b) = mesh.face_bounds(f);
                    (b[0] - a[0]).max(b[1] - a[1]).max(b[2] - a[2])
                })
                .sum::<f64>()
                / n as f64
        };
        let by_count = (size[0] * size[1] * size[2] / MAX_CELLS as f64).cbrt();
        let mut cell = (2.0 * mean_extent).max(by_count).max(1e-6);
        let dims_for = |cell: f64| size.map(|s| ((s / cell).ceil() as usize).max(1));
        let mut dims = dims_for(cell);
        while dims[0] * dims[1] * dims[2] > MAX_CELLS {
            cell *= 1.05;
            dims = dims_for(cell);
        }
        let cells = dims[0] * dims[1] * dims[2];
        let mut grid = FaceGrid { mesh, lo, cell, dims, starts: Vec::new(), faces: Vec::new() };
        // Two passes over the faces: count per cell, then place each face from the end of its
        // cell's row backwards, so no second per-cell array is needed.
        let mut ends = vec![0u32; cells + 1];
        for f in 0..n {
            grid.for_cells_of(f, |c| ends[c] += 1);
        }
        let mut total = 0u32;
        for s in ends.iter_mut() {
            total += *s;
            *s = total;
        }
        let mut faces = vec![0u32; total as usize];
        for f in (0..n).rev() {
            grid.for_cells_of(f, |c| {
                ends[c] -= 1;
                faces[ends[c] as usize] = f as u32;
            });
        }
        grid.starts = ends;
        grid.faces = faces;
        grid
    }

    /// Call `visit` with every cell face `f`'s box (padded by a hair, for the inclusive edges of
    /// the ray test) meets.
    fn for_cells_of(&self, f: usize, mut visit: impl FnMut(usize)) {
        let (a, b) = self.mesh.face_bounds(f);
        let pad = 1e-6 * self.cell;
        let range = |k: usize| {
            let i0 =
                (((a[k] - pad - self.lo[k]) / self.cell).floor().max(0.0) as usize).min(self.dims[k] - 1);
            let i1 =
                (((b[k] + pad - self.lo[k]) / self.cell).floor().max(0.0) as usize).min(self.dims[k] - 1);
            i0..=i1
        };
        let (rx, ry, rz) = (range(0), range(1), range(2));
        for z in rz {
            for y in ry.clone() {
                for x in rx.clone() {
                    visit((z * self.dims[1] + y) * self.dims[0] + x);
                }
            }
        }
    }

    #[cfg(test)]
    /// Nearest face crossed by the ray `origin + t·dir` (dir of unit length) with `t_min < t ≤ t_max`
    /// whose crossing matches `want`.
    pub(crate) fn closest_hit(
        &self,
        origin: [f64; 3],
        dir: [f64; 3],
        t_min: f64,
        t_max: f64,
        want: Crossing,
    ) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        self.traverse(origin, dir, t_min, t_max, |hit, limit| {
            let ok = match want {
                Crossing::Any => true,
                Crossing::Entering => !hit.exiting,
                Crossing::Exiting => hit.exiting,
            };
            if ok && best.is_none_or(|b| hit.t < b.t) {
                best = Some(hit);
                hit.t
            } else {
                limit
            }
        });
        best
    }

    /// In one pass: the nearest face entered, and the nearest face left (exiting) beyond
    /// `exit_after`, both within `(t_min, t_max]`.
    pub(crate) fn entry_and_exit(
        &self,
        origin: [f64; 3],
        dir: [f64; 3],
        t_min: f64,
        exit_after: f64,
        t_max: f64,
    ) -> (Option<Hit>, Option<Hit>) {
        let (mut entry, mut exit): (Option<Hit>, Option<Hit>) = (None, None);
        self.traverse(origin, dir, t_min, t_max, |hit, _| {
            if !hit.exiting && entry.is_none_or(|f| hit.t < f.t) {
                entry = Some(hit);
            }
            if hit.exiting && hit.t > exit_after && exit.is_none_or(|e| hit.t < e.t) {
                exit = Some(hit);
            }
            // An entry farther than the nearest exit cannot be the wall the point is on.
            exit.map_or(t_max, |e| e.t)
        });
        (entry, exit)
    }

    /// Visit every face in the cells the ray crosses within `(t_min, limit]`, nearer cells first;
    /// `on_hit` gets each hit and the current limit and returns the new limit (cells beyond it are
    /// not visited). A face in several cells may be reported more than once.
    fn traverse(
        &self,
        origin: [f64; 3],
        dir: [f64; 3],
        t_min: f64,
        t_max: f64,
        mut on_hit: impl FnMut(Hit, f64) -> f64,
    ) {
        if self.faces.is_empty() {
            return;
        }
        let hi = [0, 1, 2].map(|k| self.lo[k] + self.dims[k] as f64 * self.cell);
        // Where the ray is inside the grid's box.
        let (mut t0, mut t1) = (t_min, t_max);
        for k in 0..3 {
            if dir[k] == 0.0 {
                if origin[k] < self.lo[k] || origin[k] > hi[k] {
                    return;
                }
                continue;
            }
            let (a, b) = ((self.lo[k] - origin[k]) / dir[k], (hi[k] - origin[k]) / dir[k]);
            t0 = t0.max(a.min(b));
            t1 = t1.min(a.max(b));
        }
        if t0 > t1 {
            return;
        }
        let at = |t: f64, k: usize| origin[k] + t * dir[k];
        let mut idx = [0, 1, 2].map(|k| {
            (((at(t0, k) - self.lo[k]) / self.cell).floor().max(0.0) as usize).min(self.dims[k] - 1)
        });
        let step = dir.map(|d| if d > 0.0 { 1i64 } else { -1 });
        // Ray distance to the next cell wall on each axis, and between walls.
        let mut next = [0, 1, 2].map(|k| {
            if dir[k] == 0.0 {
                f64::INFINITY
            } else {
                let wall = self.lo[k] + (idx[k] as f64 + if dir[k] > 0.0 { 1.0 } else { 0.0 }) * self.cell;
                (wall - origin[k]) / dir[k]
            }
        });
        let delta = dir.map(|d| if d == 0.0 { f64::INFINITY } else { self.cell / d.abs() });
        let mut limit = t1;
        let mut enter = t0;
        loop {
            if enter > limit {
                return;
            }
            let c = (idx[2] * self.dims[1] + idx[1]) * self.dims[0] + idx[0];
            for &f in &self.faces[self.starts[c] as usize..self.starts[c + 1] as usize] {
                if let Some((t, exiting)) = ray_triangle(origin, dir, &self.mesh.corners(f as usize)) {
                    if t > t_min && t <= limit {
                        limit = on_hit(Hit { t, face: f, exiting }, limit).min(t1);
                    }
                }
            }
            let k = if next[0] <= next[1] && next[0] <= next[2] {
                0
            } else if next[1] <= next[2] {
                1
            } else {
                2
            };
            enter = next[k];
            let moved = idx[k] as i64 + step[k];
            if moved < 0 || moved >= self.dims[k] as i64 {
                return;
            }
            idx[k] = moved as usize;
            next[k] += delta[k];
        }
    }
}

/// Möller–Trumbore with slightly inclusive edges, so a ray through a shared edge or a vertex (common
/// at rims and with f32-rounded STL coordinates) is not lost between two faces.
fn ray_triangle(o: [f64; 3], d: [f64; 3], t: &[[f64; 3]; 3]) -> Option<(f64, bool)> {
    const EDGE: f64 = 1e-6;
    let e1 = sub(t[1], t[0]);
    let e2 = sub(t[2], t[0]);
    let p = cross(d, e2);
    let det = dot(e1, p);
    let scale = dot(e1, e1).max(dot(e2, e2));
    if det.abs() <= 1e-12 * scale {
        return None;
    }
    let inv = 1.0 / det;
    let s = sub(o, t[0]);
    let u = dot(s, p) * inv;
    if !(-EDGE..=1.0 + EDGE).contains(&u) {
        return None;
    }
    let q = cross(s, e1);
    let v = dot(d, q) * inv;
    if v < -EDGE || u + v > 1.0 + EDGE {
        return None;
    }
    let dist = dot(e2, q) * inv;
    // det = e1·(d×e2) = −d·(e1×e2): negative when the face normal points along the ray.
    Some((dist, det < 0.0))
}

use crate::mesh::vector::{cross, dot, sub};

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::shapes;

    #[test]
    fn ray_from_axis_hits_cylinder_at_radius_and_reports_crossing() {
        let m = shapes::cylinder(10.0, 20.0, 64, 8);
        let grid = FaceGrid::new(&m);
        // From the axis outward: the outward-facing wall is crossed leaving (normal along the ray).
        let h = grid.closest_hit([0.0, 7.3, 0.0], [1.0, 0.0, 0.0], 0.0, 100.0, Crossing::Any).unwrap();
        assert!(h.exiting);
        assert!((h.t - 10.0).abs() < 0.02, "t = {}", h.t);
        assert!(grid.closest_hit([0.0, 7.3, 0.0], [1.0, 0.0, 0.0], 0.0, 100.0, Crossing::Entering).is_none());
        // From outside inward: first crossing enters.
        let h = grid.closest_hit([0.0, 5.0, 30.0], [0.0, 0.0, -1.0], 0.0, 100.0, Crossing::Any).unwrap();
        assert!(!h.exiting && (h.t - 20.0).abs() < 0.02);
        let far =
            grid.closest_hit([0.0, 5.0, 30.0], [0.0, 0.0, -1.0], 0.0, 100.0, Crossing::Exiting).unwrap();
        assert!((far.t - 40.0).abs() < 0.02);
        let (entry, exit) = grid.entry_and_exit([0.0, 5.0, 30.0], [0.0, 0.0, -1.0], 0.0, 20.5, 100.0);
        assert!(!entry.unwrap().exiting && (entry.unwrap().t - 20.0).abs() < 0.02);
        assert!((exit.unwrap().t - 40.0).abs() < 0.02);
        // Above the cylinder: nothing.
        assert!(grid.closest_hit([0.0, 25.0, 30.0], [0.0, 0.0, -1.0], 0.0, 100.0, Crossing::Any).is_none());
    }

    #[test]
    fn a_dense_shell_gets_a_bounded_grid() {
        // 2.6M faces in a 100 mm box: at most MAX_CELLS cells, each face in a few of them.
        let m = shapes::vase(50.0, 100.0, 1200, 1100);
        let grid = FaceGrid::new(&m);
        assert!(grid.starts.len() <= MAX_CELLS + 1, "{}", grid.starts.len());
        assert!(grid.faces.len() < 8 * m.face_count(), "{} entries", grid.faces.len());
    }

    #[test]
    fn brute_force_agrees_on_random_rays() {
        let m = shapes::vase(20.0, 40.0, 100, 30);
        let grid = FaceGrid::new(&m);
        let mut seed = 12345u64;
        let mut rnd = || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        };
        for _ in 0..300 {
            let o = [rnd() * 40.0, 20.0 + rnd() * 30.0, rnd() * 40.0];
            let d = [rnd(), rnd(), rnd()];
            let n = dot(d, d).sqrt();
            let d = [d[0] / n, d[1] / n, d[2] / n];
            let fast = grid.closest_hit(o, d, 0.0, 1e9, Crossing::Any).map(|h| h.t);
            let slow = (0..m.face_count())
                .filter_map(|f| ray_triangle(o, d, &m.corners(f)).map(|x| x.0))
                .filter(|&t| t > 0.0)
                .min_by(f64::total_cmp);
            assert_eq!(fast.is_some(), slow.is_some(), "ray {o:?} {d:?}");
            if let (Some(a), Some(b)) = (fast, slow) {
                assert!((a - b).abs() < 1e-9, "{a} vs {b}");
            }
        }
    }
}
