//! A coarser copy of a dense open band, for flattening: vertex clustering that keeps both rims.
//!
//! Interior vertices are grouped by a cubic grid, rim vertices by arc length along their own loop
//! (so a rim stays a rim), and each group is replaced by one of its own vertices: the copy's
//! vertices are input vertices and its faces chords of the input, close to it where the surface is
//! smooth at the cell's scale. A copy that is not a clean band (clustering can pinch a thin part) is
//! refused and a finer cell tried.

use super::{topology, TriMesh};
use rayon::prelude::*;

/// The simplified copy.
#[derive(Clone, Debug)]
pub(crate) struct Simplified {
    /// The copy: an oriented band with two boundary loops.
    pub mesh: TriMesh,
    /// The copy's two boundary loops, as [`topology::check_lampshade`] found them.
    pub loops: [Vec<u32>; 2],
}

/// Rim clusters have this bit set, interior ones not.
const RIM: u64 = 1 << 63;

fn cluster_once(mesh: &TriMesh, rims: [&[u32]; 2], cell: f64) -> Option<(TriMesh, [Vec<u32>; 2])> {
    let n = mesh.vertex_count();
    let (lo, _) = mesh.bounds()?;
    let mut key = vec![0u64; n];
    key.par_iter_mut().zip(&mesh.positions).for_each(|(k, p)| {
        // Truncation is the floor of a number made non-negative: no libm call per coordinate.
        let c = [0, 1, 2].map(|d| (((p[d] - lo[d]) / cell).max(0.0) as u64).min((1 << 20) - 1));
        *k = (c[0] << 40) | (c[1] << 20) | c[2];
    });
    for (l, rim) in rims.iter().enumerate() {
        let mut run = 0.0;
        let mut chunk = 0u64;
        for (i, &v) in rim.iter().enumerate() {
            if i > 0 {
                let (a, b) = (mesh.positions[rim[i - 1] as usize], mesh.positions[v as usize]);
                run += ((0..3).map(|d| (a[d] - b[d]).powi(2)).sum::<f64>()).sqrt();
                if run >= cell {
                    run = 0.0;
                    chunk += 1;
                }
            }
            key[v as usize] = RIM | ((l as u64) << 62) | chunk;
        }
    }
    // (key, vertex) pairs sorted as they are: no look-up through `key` per comparison, and a
    // cluster's members come in vertex order.
    let mut order: Vec<(u64, u32)> = key.into_par_iter().zip(0..n as u32).collect();
    order.par_sort_unstable();
    // Cluster id per vertex, and one representative per cluster: the member nearest the mean
    // (interior), or the first (rim, any member lies on the rim).
    let mut cluster = vec![0u32; n];
    let mut rep: Vec<u32> = Vec::new();
    for members in order.chunk_by(|a, b| a.0 == b.0) {
        let id = rep.len() as u32;
        let mut mean = [0.0; 3];
        for &(_, v) in members {
            cluster[v as usize] = id;
            for (m, x) in mean.iter_mut().zip(mesh.positions[v as usize]) {
                *m += x / members.len() as f64;
            }
        }
        let first = members[0].1;
        let best = if members[0].0 & RIM != 0 {
            first
        } else {
            let d2 = |v: u32| (0..3).map(|d| (mesh.positions[v as usize][d] - mean[d]).powi(2)).sum::<f64>();
            members.iter().map(|m| m.1).min_by(|&a, &b| d2(a).total_cmp(&d2(b))).unwrap_or(first)
        };
        rep.push(best);
    }
    let mut faces: Vec<[u32; 3]> = mesh
        .triangles
        .par_iter()
        .map(|t| t.map(|v| cluster[v as usize]))
        .filter(|t| t[0] != t[1] && t[1] != t[2] && t[0] != t[2])
        .collect();
    // A face collapsed onto another one (same three clusters) is dropped: keep one of each set.
    let canon = |t: &[u32; 3]| {
        let mut s = *t;
        s.sort_unstable();
        s
    };
    faces.par_sort_unstable_by_key(canon);
    faces.dedup_by(|a, b| canon(a) == canon(b));
    // Compact to the clusters still used.
    let mut new_id = vec![u32::MAX; rep.len()];
    let mut positions = Vec::new();
    for t in &mut faces {
        for c in t.iter_mut() {
            if new_id[*c as usize] == u32::MAX {
                new_id[*c as usize] = positions.len() as u32;
                positions.push(mesh.positions[rep[*c as usize] as usize]);
            }
            *c = new_id[*c as usize];
        }
    }
    let copy = TriMesh::new(positions, faces);
    // One piece, two loops, χ = 0: check_lampshade tests all three.
    let loops = topology::check_lampshade(&copy).ok()?;
    Some((copy, loops))
}

/// A copy of the band `mesh` (rims `rims`) with about `target_faces` faces, or `None` when it has
/// no more than that already or no clustering down to a quarter of the first cell gave a clean band.
pub(crate) fn simplify_band(mesh: &TriMesh, rims: [&[u32]; 2], target_faces: usize) -> Option<Simplified> {
    if mesh.face_count() <= target_faces || target_faces < 8 {
        return None;
    }
    // A surface of area A with unit normal n meets about A (|nx| + |ny| + |nz|) / h² cubes of side
    // h (a cylinder 1.27 A / h²): weighed so, the copy has about `target_faces` faces, two per
    // cluster, where the bare area gave a third more.
    let cubes_area: f64 = (0..mesh.face_count())
        .into_par_iter()
        .map(|f| {
            let [a, b, c] = mesh.corners(f);
            let (u, v) = ([0, 1, 2].map(|d| b[d] - a[d]), [0, 1, 2].map(|d| c[d] - a[d]));
            let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
            0.5 * (n[0].abs() + n[1].abs() + n[2].abs())
        })
        .sum();
    let first = (2.0 * cubes_area / target_faces as f64).sqrt();
    [1.0, 0.5, 0.25].iter().find_map(|&f| {
        let cell = first * f;
        cluster_once(mesh, rims, cell).map(|(mesh, loops)| Simplified { mesh, loops })
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::shapes;

    #[test]
    fn a_dense_cylinder_becomes_a_coarser_band_on_its_own_vertices() {
        let m = shapes::cylinder(30.0, 40.0, 400, 150);
        let [a, b] = topology::check_lampshade(&m).unwrap();
        let s = simplify_band(&m, [&a, &b], 20_000).expect("a clean band");
        let f = s.mesh.face_count();
        assert!(f < m.face_count() / 2 && f > 5_000, "{f} faces");
        assert_eq!(topology::euler_characteristic(&s.mesh), 0);
        // Every vertex of the copy is an input vertex: on the cylinder.
        for p in &s.mesh.positions {
            assert!(((p[0] * p[0] + p[2] * p[2]).sqrt() - 30.0).abs() < 1e-9);
        }
        // The rims stay at the rims' heights.
        let [ra, rb] = topology::check_lampshade(&s.mesh).unwrap();
        for lp in [ra, rb] {
            let y = s.mesh.positions[lp[0] as usize][1];
            assert!(y.abs() < 1e-9 || (y - 40.0).abs() < 1e-9);
            assert!(lp.iter().all(|&v| (s.mesh.positions[v as usize][1] - y).abs() < 1e-9));
        }
    }
}
