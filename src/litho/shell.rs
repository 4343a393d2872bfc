//! §3.5: the outer wall by Poisson reconstruction (Eq. 3.9–3.10), exact offsets (Eq. 3.11–3.12), and
//! the closed solid (rims filled, inner wall reversed).

use super::laplacian::System;
use super::orient::{cross, dot, norm, sub};
use crate::mesh::TriMesh;

/// Area-weighted unit vertex normals.
pub fn vertex_normals(mesh: &TriMesh) -> Vec<[f64; 3]> {
    let mut n = vec![[0.0; 3]; mesh.positions.len()];
    for (f, t) in mesh.triangles.iter().enumerate() {
        let [a, b, c] = mesh.corners(f);
        let fn_ = cross(sub(b, a), sub(c, a));
        for &v in t {
            for k in 0..3 {
                n[v as usize][k] += fn_[k];
            }
        }
    }
    for v in &mut n {
        let l = norm(*v);
        *v = if l > 0.0 { v.map(|c| c / l) } else { [0.0; 3] };
    }
    n
}

/// The outer wall's positions and how many offset directions needed the normal instead of Eq. 3.11.
#[derive(Clone, Debug)]
pub struct OuterWall {
    /// One outer vertex per surface vertex, exactly `thickness[i]` from it.
    pub positions: Vec<[f64; 3]>,
    /// Vertices whose reconstructed direction e pointed too far from the normal (replaced by it).
    pub normal_fallbacks: usize,
}

/// Eq. 3.9–3.12 on the uncut `surface`. `system` is its Laplacian with the top and bottom loops fixed.
///
/// Offsetting each triangle along its normal keeps its gradients (a translation), so the Poisson
/// right-hand side of Eq. 3.9 is L·x0 and the unknown displacement u = x − x0 solves L u = 0 with the
/// rim values of Eq. 3.10 (here every rim vertex, not only odd ones, so one factorisation also serves
/// the flattening). Eq. 3.12 then places each vertex at d_i along e = u normalised.
pub fn outer_wall(surface: &TriMesh, thickness: &[f64], system: &System, rims: &[&[u32]]) -> OuterWall {
    let n = surface.positions.len();
    let normals = vertex_normals(surface);
    let mut cols = vec![vec![0.0; n]; 3];
    for rim in rims {
        for &v in *rim {
            for (k, col) in cols.iter_mut().enumerate() {
                col[v as usize] = normals[v as usize][k] * thickness[v as usize];
                // Eq. 3.10
            }
        }
    }
    let u = system.solve(&cols, None);
    let mut normal_fallbacks = 0;
    let positions = (0..n)
        .map(|i| {
            let e = [u[0][i], u[1][i], u[2][i]]; // Eq. 3.11
            let nn = normals[i];
            let el = norm(e);
            // The reconstructed direction must lean outward; else fall back to the normal.
            let dir = if el > 1e-12 && dot(e, nn) > 0.5 * el {
                e.map(|c| c / el)
            } else {
                normal_fallbacks += 1;
                nn
            };
            let p = surface.positions[i];
            [0, 1, 2].map(|k| p[k] + dir[k] * thickness[i]) // Eq. 3.12 with e normalised
        })
        .collect();
    OuterWall { positions, normal_fallbacks }
}

/// The closed solid: inner wall (surface reversed, facing the axis), outer wall, and rim strips joining
/// them along every boundary edge. Vertices 0..n are the inner wall, n..2n the outer wall.
pub fn close(surface: &TriMesh, outer: &[[f64; 3]], boundary_edges: &[[u32; 2]]) -> TriMesh {
    let n = surface.positions.len() as u32;
    let mut positions = Vec::with_capacity(2 * n as usize);
    positions.extend_from_slice(&surface.positions);
    positions.extend_from_slice(outer);
    let mut triangles = Vec::with_capacity(2 * surface.triangles.len() + 2 * boundary_edges.len());
    triangles.extend(surface.triangles.iter().map(|&[a, b, c]| [a, c, b]));
    triangles.extend(surface.triangles.iter().map(|&[a, b, c]| [a + n, b + n, c + n]));
    // A boundary edge a→b of the surface is b→a on the reversed inner wall and a'→b' outside, so the
    // rim quad runs a→b and b'→a'.
    for &[a, b] in boundary_edges {
        triangles.push([a, b, b + n]);
        triangles.push([a, b + n, a + n]);
    }
    TriMesh::new(positions, triangles)
}
