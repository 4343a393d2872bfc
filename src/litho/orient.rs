//! Bring a surface into the paper's frame: axis +y, front +z, normals pointing away from the axis.

use crate::mesh::TriMesh;
use rayon::prelude::*;
use std::borrow::Cow;

/// A quarter turn that maps the surface's axis onto +y (CAD exports usually stand on +z).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum AxisTurn {
    /// The axis already is y.
    None,
    /// (x, y, z) → (x, z, −y): +z becomes +y and the old −y side becomes the front.
    ZToY,
    /// (x, y, z) → (−y, x, z): +x becomes +y.
    XToY,
}

impl AxisTurn {
    /// Apply the turn to a point.
    pub fn apply(self, p: [f64; 3]) -> [f64; 3] {
        match self {
            AxisTurn::None => p,
            AxisTurn::ZToY => [p[0], p[2], -p[1]],
            AxisTurn::XToY => [-p[1], p[0], p[2]],
        }
    }

    /// Undo the turn.
    pub(crate) fn invert(self, p: [f64; 3]) -> [f64; 3] {
        match self {
            AxisTurn::None => p,
            AxisTurn::ZToY => [p[0], -p[2], p[1]],
            AxisTurn::XToY => [p[1], -p[0], p[2]],
        }
    }

    /// A line for the report, `None` when nothing was turned.
    pub fn warning(self) -> Option<String> {
        match self {
            AxisTurn::None => None,
            AxisTurn::ZToY => {
                Some("rotated +z axis to +y (the surface stood on z; front is its old -y side)".into())
            }
            AxisTurn::XToY => Some("rotated +x axis to +y (the surface lay along x)".into()),
        }
    }
}

/// The surface in the paper's frame and how it got there.
#[derive(Clone, Debug)]
pub struct Oriented {
    /// The surface, turned (and with faces flipped if they pointed inward), unused vertices dropped.
    pub mesh: TriMesh,
    /// Index in the input of each vertex of `mesh`.
    pub source_vertex: Vec<u32>,
    /// The turn applied.
    pub turn: AxisTurn,
    /// Whether faces were flipped so that normals point away from the axis.
    pub flipped: bool,
    /// Bottom loop (lower y), as vertices of `mesh`, in face orientation.
    pub bottom: Vec<u32>,
    /// Top loop.
    pub top: Vec<u32>,
}

/// Mean position of a loop's vertices.
pub(crate) fn centroid(mesh: &TriMesh, lp: &[u32]) -> [f64; 3] {
    let mut c = [0.0; 3];
    for &v in lp {
        for (ck, pk) in c.iter_mut().zip(mesh.positions[v as usize]) {
            *ck += pk;
        }
    }
    c.map(|x| x / lp.len().max(1) as f64)
}

/// Newell normal of a closed polygon (robust for non-planar loops).
fn loop_normal(mesh: &TriMesh, lp: &[u32]) -> [f64; 3] {
    let mut n = [0.0; 3];
    for i in 0..lp.len() {
        let a = mesh.positions[lp[i] as usize];
        let b = mesh.positions[lp[(i + 1) % lp.len()] as usize];
        n[0] += (a[1] - b[1]) * (a[2] + b[2]);
        n[1] += (a[2] - b[2]) * (a[0] + b[0]);
        n[2] += (a[0] - b[0]) * (a[1] + b[1]);
    }
    n
}

/// Point on the axis line (through the two loop centroids) at height `y`.
pub(crate) fn axis_point(c0: [f64; 3], c1: [f64; 3], y: f64) -> [f64; 3] {
    let dy = c1[1] - c0[1];
    let t = if dy.abs() > 1e-12 { (y - c0[1]) / dy } else { 0.5 };
    [c0[0] + t * (c1[0] - c0[0]), y, c0[2] + t * (c1[2] - c0[2])]
}

/// Turn `mesh` (with its two boundary `loops`) into the paper's frame. A mesh given by value is
/// turned in place when every vertex is used, as in every reader's mesh: at 2M vertices the copy
/// was 96 MB and a tenth of a second.
pub fn orient<'a>(mesh: impl Into<Cow<'a, TriMesh>>, loops: &[Vec<u32>; 2]) -> Oriented {
    let mesh = mesh.into();
    // Drop unused vertices: they would give empty Laplacian rows.
    let mut used = vec![false; mesh.positions.len()];
    for t in &mesh.triangles {
        for &v in t {
            used[v as usize] = true;
        }
    }
    let mut map = vec![u32::MAX; mesh.positions.len()];
    let mut source_vertex = Vec::with_capacity(mesh.positions.len());
    for (v, _) in used.iter().enumerate().filter(|(_, &u)| u) {
        map[v] = source_vertex.len() as u32;
        source_vertex.push(v as u32);
    }
    let c0 = centroid(&mesh, &loops[0]);
    let c1 = centroid(&mesh, &loops[1]);
    let mut axis = [c1[0] - c0[0], c1[1] - c0[1], c1[2] - c0[2]];
    let (lo, hi) = mesh.bounds().unwrap_or(([0.0; 3], [1.0; 3]));
    let diag = (0..3).map(|k| (hi[k] - lo[k]).powi(2)).sum::<f64>().sqrt();
    if (axis.iter().map(|a| a * a).sum::<f64>()).sqrt() < 1e-6 * diag {
        // Concentric loops (a flat ring): the axis is the loops' plane normal.
        axis = loop_normal(&mesh, &loops[0]);
    }
    let turn = if axis[1].abs() >= axis[0].abs() && axis[1].abs() >= axis[2].abs() {
        AxisTurn::None
    } else if axis[2].abs() >= axis[0].abs() {
        AxisTurn::ZToY
    } else {
        AxisTurn::XToY
    };
    // A reader's mesh uses every vertex: then the ids stay and the faces are kept as they are.
    let all_used = source_vertex.len() == mesh.positions.len();
    let mut lps = [0, 1].map(|i| loops[i].iter().map(|&v| map[v as usize]).collect::<Vec<u32>>());
    let mut out = match mesh {
        Cow::Owned(mut m) if all_used => {
            if turn != AxisTurn::None {
                m.positions.par_iter_mut().for_each(|p| *p = turn.apply(*p));
            }
            m
        }
        m => {
            let positions: Vec<[f64; 3]> =
                source_vertex.par_iter().map(|&v| turn.apply(m.positions[v as usize])).collect();
            let triangles: Vec<[u32; 3]> = if all_used {
                m.triangles.clone()
            } else {
                m.triangles.par_iter().map(|t| t.map(|v| map[v as usize])).collect()
            };
            TriMesh::new(positions, triangles)
        }
    };
    drop(map);
    let (mut c0, mut c1) = (centroid(&out, &lps[0]), centroid(&out, &lps[1]));
    if c0[1] > c1[1] {
        lps.swap(0, 1);
        std::mem::swap(&mut c0, &mut c1);
    }
    // Outward test: face normals against the direction away from the axis, area weighted.
    let outward: f64 = (0..out.triangles.len())
        .into_par_iter()
        .map(|f| {
            let [a, b, c] = out.corners(f);
            let n = cross(sub(b, a), sub(c, a));
            let m = [(a[0] + b[0] + c[0]) / 3.0, (a[1] + b[1] + c[1]) / 3.0, (a[2] + b[2] + c[2]) / 3.0];
            let ap = axis_point(c0, c1, m[1]);
            n[0] * (m[0] - ap[0]) + n[2] * (m[2] - ap[2])
        })
        .sum();
    let flipped = outward < 0.0;
    if flipped {
        out.triangles.par_iter_mut().for_each(|t| t.swap(1, 2));
        for lp in &mut lps {
            lp.reverse();
        }
    }
    let [bottom, top] = lps;
    Oriented { mesh: out, source_vertex, turn, flipped, bottom, top }
}

use crate::mesh::vector::{cross, sub};

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::{shapes, topology};

    #[test]
    fn z_axis_shade_is_turned_and_inward_faces_flipped() {
        let m = shapes::cylinder(10.0, 30.0, 16, 3);
        let mut z = m.clone();
        for p in &mut z.positions {
            *p = AxisTurn::ZToY.invert(*p);
        }
        for t in &mut z.triangles {
            t.swap(1, 2);
        }
        let loops = topology::check_lampshade(&z).unwrap();
        let o = orient(&z, &loops);
        assert_eq!(o.turn, AxisTurn::ZToY);
        assert!(o.flipped);
        assert_eq!(o.source_vertex, (0..m.vertex_count() as u32).collect::<Vec<_>>());
        for (p, q) in o.mesh.positions.iter().zip(&m.positions) {
            assert!((0..3).all(|k| (p[k] - q[k]).abs() < 1e-12));
        }
        assert_eq!(o.mesh.triangles, m.triangles);
        assert!(o.mesh.positions[o.top[0] as usize][1] > 29.0);
        // Given by value, the same surface is turned in place to the same result.
        let owned = orient(z.clone(), &loops);
        assert_eq!(owned.mesh, o.mesh);
        assert_eq!((owned.turn, owned.flipped), (o.turn, o.flipped));
        assert_eq!((&owned.bottom, &owned.top, &owned.source_vertex), (&o.bottom, &o.top, &o.source_vertex));
    }
}
